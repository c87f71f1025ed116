"""Shared on-policy machinery: the epoch batch, the PPO-style update loop, the algorithm shell.

``docs/algorithms.md`` §1 is the specification. An algorithm module (``acpo.py``, …) owns an
:class:`OnPolicyCore` and writes its ``update()`` as the order of operations of its spec
section, calling :meth:`OnPolicyCore.prepare_batch`, :meth:`OnPolicyCore.policy_loop` with its
own pure actor loss, and :meth:`OnPolicyCore.finish_epoch`.

Step-driven API (``docs/architecture.md`` §4), the same for every algorithm:
``act(obs) -> (action, logp)``, ``record(transition)``, ``epoch_ready``,
``update() -> dict[str, float]``, ``state_dict()`` / ``load_state_dict()``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from acpo_learner.algos.compiled import (
    BACKENDS,
    CompiledStep,
    CompileUnavailable,
    resolve_backend,
)
from acpo_learner.config import option, validate
from acpo_learner.core.buffer import Episode, RolloutBuffer, Transition, gae
from acpo_learner.core.episodes import EpisodeWindow
from acpo_learner.core.networks import (
    StackedCritics,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    gaussian_log_prob_from_z,
)
from acpo_learner.core.normalizer import RunningNormalizer
from acpo_learner.core.optim import (
    Adam,
    clip_grad_norm_,
    flatten_parameters,
    parameter_major_index,
)
from acpo_learner.core.policy import Policy, sampling_seed

LOGGER = logging.getLogger("acpo_learner")


@dataclass(frozen=True)
class OnPolicyConfig:
    """Shared on-policy hyperparameters (OmniSafe 0.5.0 defaults, algorithms.md §1.6)."""

    total_steps: int = option(10_000_000, "total env steps (sets the actor LR decay)", low=1)
    steps_per_epoch: int = option(20_000, "env steps per epoch, summed over vector envs", low=1)
    gamma: float = option(0.99, "reward discount", low=0.0, high=1.0)
    cost_gamma: float = option(0.99, "cost discount", low=0.0, high=1.0)
    gae_lambda: float = option(0.95, "GAE lambda for the reward", low=0.0, high=1.0)
    cost_gae_lambda: float = option(0.95, "GAE lambda for the cost", low=0.0, high=1.0)
    actor_hidden: tuple[int, ...] = option((64, 64), "actor hidden layer sizes (tanh)", low=1)
    critic_hidden: tuple[int, ...] = option((64, 64), "critic hidden layer sizes (tanh)", low=1)
    actor_lr: float = option(3e-4, "actor Adam learning rate (initial)", low=0.0)
    critic_lr: float = option(3e-4, "critic Adam learning rate (constant)", low=0.0)
    lr_decay: bool = option(True, "decay the actor LR linearly to 0 over all epochs")
    batch_size: int = option(64, "minibatch size", low=1)
    update_iters: int = option(40, "maximum passes over the epoch's batch", low=1)
    target_kl: float = option(0.02, "KL(old||new) threshold of the early stop", low=0.0)
    kl_early_stop: bool = option(True, "stop the passes once KL_D exceeds target_kl")
    clip: float = option(0.2, "PPO ratio clip range epsilon", low=0.0)
    max_grad_norm: float = option(40.0, "gradient-norm clip (actor and each critic)", low=0.0)
    critic_l2: float = option(0.001, "critic L2 coefficient (sum of squared params)", low=0.0)
    entropy_coef: float = option(0.0, "entropy bonus coefficient", low=0.0)
    obs_normalize: bool = option(True, "running observation normalization")
    obs_clip: float = option(5.0, "clip normalized observations to +-obs_clip", low=0.0)
    standardize_reward_adv: bool = option(True, "standardize reward advantages over the batch")
    center_cost_adv: bool = option(True, "subtract the batch mean from cost advantages")
    cost_limit: tuple[float, ...] = option((25.0,), "episode cost limit b (one, or one per cost)")
    jc_window: int = option(50, "finished episodes in the J_c window", low=1)
    torch_threads: int = option(1, "torch intra-op threads (1 is fastest for 64-64 nets)", low=1)
    grad_backend: str = option(
        "auto",
        "how a minibatch step is computed: 'compiled' (torch.compile of the whole step), "
        "'hand' (eager, closed-form gradients), 'autograd' (eager, the reference losses "
        "through autograd); 'auto' = $ACPO_GRAD_BACKEND, else compiled",
        choices=BACKENDS,
    )

    def __post_init__(self) -> None:
        validate(self)

    def cost_limits(self, num_costs: int) -> np.ndarray:
        """The limits as a ``(K,)`` vector (a single value applies to every cost)."""
        if len(self.cost_limit) == 1:
            return np.full(num_costs, self.cost_limit[0])
        if len(self.cost_limit) != num_costs:
            raise ValueError(f"cost_limit has {len(self.cost_limit)} values for {num_costs} costs")
        return np.asarray(self.cost_limit, dtype=np.float64)


class Batch(NamedTuple):
    """One epoch (or a minibatch of it) as flat tensors over M samples.

    obs (M, obs_dim) normalized; act (M, act_dim); logp_old (M,); adv_r (M,) standardized;
    adv_c (M, K) centered; target_v (M, 1+K) value targets (reward, then costs); mean_old
    (M, act_dim) and log_std_old (act_dim,) of the snapshot pi_old.
    """

    obs: torch.Tensor
    act: torch.Tensor
    logp_old: torch.Tensor
    adv_r: torch.Tensor
    adv_c: torch.Tensor
    target_v: torch.Tensor
    mean_old: torch.Tensor
    log_std_old: torch.Tensor

    @property
    def size(self) -> int:
        return self.obs.shape[0]

    def select(self, index: torch.Tensor | slice) -> Batch:
        """Rows ``index`` of every per-sample field (``log_std_old`` is shared)."""
        *per_sample, log_std_old = self
        return Batch(*(v[index] for v in per_sample), log_std_old)

    def minibatches(self, size: int) -> Iterator[Batch]:
        """Consecutive minibatches of ``size`` rows (the last one may be smaller): one split
        per field rather than one slice per field and minibatch."""
        *per_sample, log_std_old = self
        for rows in zip(*(v.split(size) for v in per_sample), strict=True):
            yield Batch(*rows, log_std_old)


@dataclass(frozen=True)
class EpochContext:
    """Per-epoch scalars an update needs, carried with the batch (never read from a logger).

    jc (K,): Ĵ_c from the episode window; jc_valid: False while no episode has finished (then
    multiplier updates are skipped, §1.3); limits (K,): the cost limits b.
    """

    jc: np.ndarray
    jc_valid: bool
    limits: np.ndarray


class PolicyEval(NamedTuple):
    """The current policy on a (mini)batch: ``logp`` and ``ratio`` (B,), ``mean`` (B, A),
    ``log_std`` (A,)."""

    logp: torch.Tensor
    ratio: torch.Tensor
    mean: torch.Tensor
    log_std: torch.Tensor


ActorLoss = Callable[[Batch, PolicyEval], tuple[torch.Tensor, dict[str, torch.Tensor]]]
#: ``(loss, stats, dL/dlogp (B,), dL/dmean (B, A), dL/dlog_std (A,))``; a gradient may be None.
HandGradient = tuple[
    torch.Tensor,
    dict[str, torch.Tensor],
    torch.Tensor | None,
    torch.Tensor | None,
    torch.Tensor | None,
]


@dataclass(frozen=True)
class HandActorLoss:
    """An actor loss that returns its own gradient in (logp, mean, log_std), so that the
    actor step runs without autograd: ``fn(mb, pe) -> HandGradient``, with ``pe`` holding
    plain tensors. An autograd loss builds a graph and runs the backward engine on every
    minibatch: about a quarter of a minibatch's time (0.2 of FOCOPS's 0.77 ms,
    ``bench/RESULTS.md``)."""

    fn: Callable[[Batch, PolicyEval], HandGradient]

    def __call__(self, mb: Batch, pe: PolicyEval) -> HandGradient:
        return self.fn(mb, pe)


@dataclass(frozen=True)
class PolicyLoss:
    """An algorithm's actor loss, written once as a differentiable function, and optionally
    its closed-form gradient. Built once per learner (so the compiled step is built once);
    the per-epoch constants (a multiplier, ACPO's shift) are passed to
    :meth:`OnPolicyCore.policy_loop` as tensors.

    * ``reference(mb, pe, *consts) -> (loss, stats)``: what the ``autograd`` and
      ``compiled`` backends differentiate;
    * ``hand(mb, pe, *consts) -> HandGradient``: the ``hand`` backend (the loss's gradient in
      logp, mean and log σ, written out; checked against ``reference`` by a test).
    """

    reference: Callable[..., tuple[torch.Tensor, dict[str, torch.Tensor]]]
    hand: Callable[..., HandGradient] | None = None

    def eager(self, backend: str, consts: tuple[torch.Tensor, ...]) -> ActorLoss | HandActorLoss:
        """The loss with ``consts`` bound, in the form the eager ``backend`` runs."""
        if backend == "hand" and self.hand is not None:
            hand = self.hand
            return HandActorLoss(lambda mb, pe: hand(mb, pe, *consts))
        reference = self.reference
        return lambda mb, pe: reference(mb, pe, *consts)


def clipped_reward_surrogate(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """S_r: mean of min(r A, clip(r) A) (to be maximised), §1.1. Differentiable (the
    reference form; the updates use :func:`clipped_surrogate_and_slope`)."""
    return torch.min(ratio * adv, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv).mean()


def pessimistic_cost_surrogate(
    ratio: torch.Tensor, adv_c: torch.Tensor, clip: float
) -> torch.Tensor:
    """S_c per constraint: mean of max(r A_c, clip(r) A_c), ``adv_c (B, K) -> (K,)``, §1.1."""
    r = ratio.unsqueeze(-1)
    return torch.max(r * adv_c, torch.clamp(r, 1.0 - clip, 1.0 + clip) * adv_c).mean(0)


def plain_cost_surrogate(ratio: torch.Tensor, adv_c: torch.Tensor) -> torch.Tensor:
    """Unclipped S_c per constraint: mean of r A_c, ``(B, K) -> (K,)``."""
    return (ratio.unsqueeze(-1) * adv_c).mean(0)


@torch.no_grad()
def clipped_surrogate_and_slope(
    ratio: torch.Tensor, adv: torch.Tensor, clip: float, pessimistic: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`clipped_reward_surrogate` (``adv (B,)``) or, pessimistic,
    :func:`pessimistic_cost_surrogate` (``adv (B, K)``), with its derivative in each ratio:
    dS/dr_t = A_t / B where the unclipped term is the one selected (ties included), 0 where
    the clipped one is; that is what autograd derives through min/max and clamp (a test
    compares them). One exception, from rounding: a ratio within a float step outside the
    clip range can give two products that round equal, and then gets slope A_t / B where
    autograd splits it (A_t / 2B); about 1e-7 of float32 samples. Returns ``(S, dS/dr)`` with
    dS/dr shaped like ``adv``."""
    r = ratio if adv.dim() == 1 else ratio.unsqueeze(-1)
    unclipped = r * adv
    clipped = torch.clamp(r, 1.0 - clip, 1.0 + clip) * adv
    if pessimistic:
        value, selected = torch.maximum(unclipped, clipped), unclipped >= clipped
    else:
        value, selected = torch.minimum(unclipped, clipped), unclipped <= clipped
    return value.mean(0), adv * (selected / adv.shape[0])


@torch.no_grad()
def plain_surrogate_and_slope(
    ratio: torch.Tensor, adv_c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`plain_cost_surrogate` and its derivative in each ratio, ``A_c / B (B, K)``."""
    return (ratio.unsqueeze(-1) * adv_c).mean(0), adv_c / adv_c.shape[0]


def clipped_surrogate_hand_loss(clip: float, name: str) -> HandActorLoss:
    """−S(θ; B) on ``mb.adv_r`` with its gradient, its value logged as ``name``: PPO's loss
    on Â, and PPO-Lag's and CPPOPID's on the combined Â^L that rides in that slot."""

    def loss(mb: Batch, pe: PolicyEval) -> HandGradient:
        surrogate, slope = clipped_surrogate_and_slope(pe.ratio, mb.adv_r, clip)
        return -surrogate, {name: surrogate}, -slope * pe.ratio, None, None

    return HandActorLoss(loss)


def cost_surrogate_and_slope(
    ratio: torch.Tensor, adv_c: torch.Tensor, clip: float, pessimistic: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The pessimistic or the plain cost surrogate (K,), with dS_c/dr (B, K)."""
    if pessimistic:
        return clipped_surrogate_and_slope(ratio, adv_c, clip, pessimistic=True)
    return plain_surrogate_and_slope(ratio, adv_c)


class OnPolicyCore:
    """Networks, optimizers, rollout storage, normalizer and episode window of one learner."""

    def __init__(
        self,
        config: OnPolicyConfig,
        obs_dim: int,
        act_dim: int,
        num_envs: int,
        num_costs: int,
        seed: int,
        train_cost_critics: bool = True,
    ) -> None:
        if config.steps_per_epoch % num_envs:
            raise ValueError(
                f"steps_per_epoch={config.steps_per_epoch} is not a multiple of "
                f"num_envs={num_envs}"
            )
        torch.set_num_threads(config.torch_threads)
        self.config = config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.num_envs, self.num_costs = num_envs, num_costs
        self.limits = config.cost_limits(num_costs)
        self.total_epochs = max(1, math.ceil(config.total_steps / config.steps_per_epoch))
        seeds = np.random.SeedSequence(seed).generate_state(2)
        with torch.random.fork_rng():
            torch.manual_seed(int(seeds[0]))
            self.policy = Policy(obs_dim, act_dim, config.actor_hidden, config.obs_clip)
            self.critics = StackedCritics(1 + num_costs, obs_dim, config.critic_hidden)
        self.seed = seed
        self.shuffle_generator = torch.Generator().manual_seed(int(seeds[1]))
        self.actor = self.policy.actor
        # One flat parameter/gradient buffer per network: Adam, the actor's gradient norm and
        # the critics' L2 term run as single kernels (the update's largest cost otherwise).
        # The critics' buffer is head-major, so per-head norms are a reshape.
        self.actor_flat = flatten_parameters(list(self.actor.parameters()))
        self.critic_flat = flatten_parameters(list(self.critics.parameters()), 1 + num_costs)
        self.actor_optimizer = Adam([self.actor_flat], lr=config.actor_lr)
        self.critic_optimizer = Adam([self.critic_flat], lr=config.critic_lr)
        # Heads that are trained: the reward critic always, the cost critics unless disabled.
        self.critic_mask = torch.tensor([1.0] + [float(train_cost_critics)] * num_costs)
        self._all_heads_trained = bool(self.critic_mask.all())
        self._critic_l2_scale = (2.0 * config.critic_l2) * self.critic_mask.unsqueeze(1)
        self.normalizer = RunningNormalizer(obs_dim, clip=config.obs_clip)
        self.buffer = RolloutBuffer(
            config.steps_per_epoch // num_envs,
            num_envs,
            obs_dim,
            act_dim,
            num_costs,
            config.cost_gamma,
        )
        self.window = EpisodeWindow(config.jc_window, num_costs)
        n, k = num_envs, num_costs
        #: (field, shape) of every field ``record()`` validates.
        self._transition_fields = (
            ("obs", (n, obs_dim)),
            ("next_obs", (n, obs_dim)),
            ("action", (n, act_dim)),
            ("logp", (n,)),
            ("reward", (n,)),
            ("cost", (n, k)),
            ("terminated", (n,)),
            ("truncated", (n,)),
        )
        self.epoch_episodes: list[Episode] = []
        self._grad_backend: str | None = None
        self._compiled: dict[tuple[int, bool], CompiledStep] = {}
        self.epoch = 0
        self.env_steps = 0
        self.behaviour_logp_gap = 0.0
        self.policy.reseed(sampling_seed(seed, self.epoch))

    # ---------------------------------------------------------------- acting and recording
    def record(self, step: Transition) -> list[Episode]:
        """Store one vector step (validated: shapes here, finiteness by the buffer), return
        the finished episodes. A rejected step raises ``ValueError`` and stores nothing."""
        for name, shape in self._transition_fields:
            value = getattr(step, name)
            if getattr(value, "shape", None) != shape and np.shape(value) != shape:
                raise ValueError(
                    f"transition field {name!r} has shape {np.shape(value)}, not {shape}"
                )
        finished = self.buffer.add(step)
        for episode in finished:
            self.window.add(episode)
        self.epoch_episodes.extend(finished)
        self.env_steps += self.num_envs
        return finished

    @property
    def epoch_ready(self) -> bool:
        return self.buffer.full

    def context(self) -> EpochContext:
        if len(self.window) == 0:
            LOGGER.warning(
                "epoch %d: no finished episode in the J_c window yet; multiplier, penalty and "
                "slack updates are skipped (algorithms.md 1.3)",
                self.epoch,
            )
        return EpochContext(
            jc=self.window.mean_cost(), jc_valid=len(self.window) > 0, limits=self.limits
        )

    # ---------------------------------------------------------------- the epoch batch
    @torch.no_grad()
    def prepare_batch(self) -> tuple[Batch, dict[str, float]]:
        """GAE for reward and costs, advantage post-processing, snapshot of pi_old (§1.2)."""
        if not self.buffer.full:
            raise RuntimeError("prepare_batch() before a full epoch was recorded")
        cfg, buf = self.config, self.buffer
        t, n, k = buf.steps, buf.num_envs, self.num_costs
        obs = self.policy.normalize(torch.from_numpy(buf.obs.reshape(t * n, -1)))
        next_obs = self.policy.normalize(torch.from_numpy(buf.next_obs.reshape(t * n, -1)))
        values = self.critics(torch.cat([obs, next_obs])).T.double().numpy()  # (2TN, 1+K)
        v, v_next = values[: t * n].reshape(t, n, 1 + k), values[t * n :].reshape(t, n, 1 + k)
        gammas = np.array([cfg.gamma] + [cfg.cost_gamma] * k)
        lams = np.array([cfg.gae_lambda] + [cfg.cost_gae_lambda] * k)
        adv, targets = gae(buf.signals, v, v_next, buf.terminated, buf.truncated, gammas, lams)
        adv = adv.reshape(t * n, 1 + k)
        adv_r, adv_c = adv[:, 0], adv[:, 1:]
        stats = {
            "adv/reward_mean": float(adv_r.mean()),
            "adv/reward_std": float(adv_r.std()),
            "adv/cost_mean": float(adv_c.mean()),
            "adv/cost_std": float(adv_c.std()),
        }
        if cfg.standardize_reward_adv:
            adv_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
        if cfg.center_cost_adv:
            adv_c = adv_c - adv_c.mean(axis=0)
        act = torch.from_numpy(np.ascontiguousarray(buf.action.reshape(t * n, -1)))
        mean_old, log_std_old = self.actor(obs)
        logp_old = gaussian_log_prob(act, mean_old, log_std_old)
        # Acting and learning must use the same policy: a gap here means stale transitions.
        logp_rollout = torch.from_numpy(buf.logp.reshape(-1).copy())
        stats["policy/behaviour_logp_gap"] = float((logp_old - logp_rollout).abs().max())
        batch = Batch(
            obs=obs,
            act=act,
            logp_old=logp_old,
            adv_r=torch.from_numpy(adv_r).float(),
            adv_c=torch.from_numpy(adv_c).float(),
            target_v=torch.from_numpy(targets.reshape(t * n, 1 + k)).float(),
            mean_old=mean_old,
            log_std_old=log_std_old.detach().clone(),
        )
        return batch, stats

    @torch.no_grad()
    def evaluate(self, batch: Batch) -> PolicyEval:
        """The current policy on the whole batch (no gradient)."""
        mean, log_std = self.actor(batch.obs)
        logp = gaussian_log_prob(batch.act, mean, log_std)
        return PolicyEval(logp, torch.exp(logp - batch.logp_old), mean, log_std)

    @torch.no_grad()
    def kl_old_new(self, batch: Batch) -> float:
        """KL_D: mean over states of KL(pi_old || pi_theta), summed over action dims (§1.1)."""
        mean, log_std = self.actor(batch.obs)
        return float(gaussian_kl(batch.mean_old, batch.log_std_old, mean, log_std).mean())

    # ---------------------------------------------------------------- the update loop
    def policy_loop(
        self,
        batch: Batch,
        actor_loss: PolicyLoss | ActorLoss | HandActorLoss | None,
        on_pass_end: Callable[[int], None] | None = None,
        train_actor: bool = True,
        consts: tuple[torch.Tensor, ...] | Callable[[], tuple[torch.Tensor, ...]] = (),
    ) -> dict[str, float]:
        """The PPO loop of §1.4: passes of shuffled minibatches, critics then actor per
        minibatch, KL early stop after each pass. ``on_pass_end(pass_index)`` runs after every
        pass that did not trigger the early stop (ACPO's ``admm_update=per_pass``).

        A :class:`PolicyLoss` runs on the configured ``grad_backend`` with ``consts`` (or,
        if ``consts`` is callable, what it returns at the start of each pass); a bare loss
        function or :class:`HandActorLoss` runs eagerly as given.

        Actor and critics have disjoint parameters and the actor loss does not depend on the
        critics, so the order of the two steps within a minibatch does not change the result.
        """
        cfg = self.config
        size, bs = batch.size, cfg.batch_size
        train_actor = train_actor and actor_loss is not None
        compiled = None
        if isinstance(actor_loss, PolicyLoss) or actor_loss is None:
            if self.grad_backend == "compiled":
                compiled = self._compiled_step(actor_loss, train_actor)
        keys: list[str] = []
        rows: list[torch.Tensor] = []  # per minibatch: the actor loss statistics, stacked
        mse_rows: list[torch.Tensor] = []  # per minibatch: each critic head's MSE
        minibatches, passes, kl, stopped = 0, 0, 0.0, False
        for pass_index in range(cfg.update_iters):
            pass_consts = tuple(consts() if callable(consts) else consts)
            step_loss = actor_loss
            if isinstance(actor_loss, PolicyLoss):
                step_loss = actor_loss.eager(self.grad_backend, pass_consts)
            shuffled = batch.select(torch.randperm(size, generator=self.shuffle_generator))
            # After the first pass every minibatch shape of the epoch has been compiled:
            # dynamo then only tells its programs apart instead of checking every guard.
            stance = compiled is not None and pass_index > 0
            with torch.compiler.set_stance("default", skip_guard_eval_unsafe=stance):
                for mb in shuffled.minibatches(bs):
                    minibatches += 1
                    if compiled is not None:
                        try:
                            row, keys, mse = compiled(mb, pass_consts)
                        except CompileUnavailable as error:
                            LOGGER.warning(
                                "torch.compile failed (%s); using grad_backend=hand", error
                            )
                            self._grad_backend, compiled = "hand", None
                            if isinstance(actor_loss, PolicyLoss):
                                step_loss = actor_loss.eager("hand", pass_consts)
                        else:
                            mse_rows.append(mse)
                            if row is not None:
                                rows.append(row)
                            continue
                    mse_rows.append(self._critic_step(mb))
                    if train_actor:
                        row, keys = self._actor_step(mb, step_loss)
                        rows.append(row)
            passes = pass_index + 1
            if train_actor:
                kl = self.kl_old_new(batch)
                if cfg.kl_early_stop and kl > cfg.target_kl:
                    stopped = True
                    break
            if on_pass_end is not None:
                on_pass_end(pass_index)
        stats: dict[str, float] = {}
        if rows:
            stats.update(zip(keys, (torch.stack(rows).sum(0) / minibatches).tolist(), strict=True))
        mse_mean = torch.stack(mse_rows).mean(0)
        stats["loss/value_reward"] = float(mse_mean[0])
        if self.num_costs:
            stats["loss/value_cost"] = float(mse_mean[1:].mean())
        stats.update(
            {
                "policy/kl": kl,
                "policy/passes": float(passes),
                "policy/early_stopped": float(stopped),
                **self.ratio_stats(batch),
            }
        )
        return stats

    @property
    def grad_backend(self) -> str:
        """The backend the minibatch steps run on (``auto`` resolved; ``hand`` after a
        failed compilation)."""
        if self._grad_backend is None:
            self._grad_backend = resolve_backend(self.config.grad_backend)
        return self._grad_backend

    def _compiled_step(self, loss: PolicyLoss | None, train_actor: bool) -> CompiledStep:
        """The compiled step for ``loss`` (built once per loss object). If the machine cannot
        compile (its first call raises :class:`CompileUnavailable`), the loop falls back to
        ``hand`` for good, with a warning (results then differ from a compiled run's to float
        rounding)."""
        key = (id(loss), train_actor)
        if key not in self._compiled:
            self._compiled[key] = CompiledStep(self, loss, train_actor)
        return self._compiled[key]

    def _critic_step(self, mb: Batch) -> torch.Tensor:
        """One Adam step of every trained critic head on ``mb``; returns each head's MSE."""
        mse = self._critic_gradient(mb)
        self._clip_critic_heads(self.config.max_grad_norm)
        self.critic_optimizer.step()
        return mse

    @torch.no_grad()
    def _critic_gradient(self, mb: Batch) -> torch.Tensor:
        """Write the critics' gradient on ``mb`` into their flat buffer; return each head's MSE.

        Loss per head: MSE(V(s), target) + critic_l2 * sum(param^2) (§1.4). The gradient is
        computed by hand (:meth:`StackedCritics.backward_into`, checked against autograd by a
        test): dMSE/dV = 2 (V - target) / B.
        """
        cfg = self.config
        outputs = self.critics.forward_saving(mb.obs)
        err = outputs[-1].squeeze(-1) - mb.target_v.T  # (1+K, B)
        mse = (err * err).mean(1)
        grad = err * self._critic_grad_scale(mb.size)
        self.critics.backward_into(outputs, grad.unsqueeze(-1))
        if self._all_heads_trained:
            self.critic_flat.grad.add_(self.critic_flat, alpha=2.0 * cfg.critic_l2)
        else:  # untrained heads (PPO's cost critic) keep a zero gradient
            heads = self.critic_flat.grad.view(1 + self.num_costs, -1)
            heads.addcmul_(self.critic_flat.view_as(heads), self._critic_l2_scale)
        return mse

    def _critic_grad_scale(self, b: int) -> torch.Tensor | float:
        """2/B per trained head (0 for untrained ones): dMSE/dV = scale * (V - target)."""
        if self._all_heads_trained:
            return 2.0 / b
        return (2.0 / b) * self.critic_mask.unsqueeze(1)

    def _actor_step(
        self, mb: Batch, actor_loss: ActorLoss | HandActorLoss
    ) -> tuple[torch.Tensor, list[str]]:
        """One Adam step of the actor on ``mb`` with the algorithm's loss; returns its
        statistics (the loss's own, then ``loss/policy``) stacked, and their names."""
        stats = self._actor_gradient(mb, actor_loss)
        clip_grad_norm_([self.actor_flat], self.config.max_grad_norm)
        self.actor_optimizer.step()
        return stats

    def _actor_gradient(
        self, mb: Batch, actor_loss: ActorLoss | HandActorLoss
    ) -> tuple[torch.Tensor, list[str]]:
        """Write the actor's gradient of ``actor_loss`` on ``mb`` into its flat buffer.

        The loss's gradient in its inputs (the log-probabilities, and the ratio computed from
        them; the Gaussian's mean; its log-std) comes from autograd, or from the loss itself
        for a :class:`HandActorLoss`. The rest of the chain is written by hand:
        d logp/d mean = z / std and d logp/d log_std = z^2 - 1 with z = (a - mean) / std, then
        the MLP trunk (:meth:`DenseMLP.backward_into`). A test checks the result against
        autograd through the whole actor.
        """
        cfg = self.config
        net, log_std_param = self.actor.mean_net, self.actor.log_std
        outputs = net.forward_saving(mb.obs)
        with torch.no_grad():
            inv_std = torch.exp(-log_std_param)
            z = (mb.act - outputs[-1]) * inv_std
            logp = gaussian_log_prob_from_z(z, log_std_param)
        if isinstance(actor_loss, HandActorLoss):
            with torch.no_grad():
                ratio = torch.exp(logp - mb.logp_old)
                pe = PolicyEval(logp, ratio, outputs[-1], log_std_param.detach())
                loss, loss_stats, g_logp, g_mean_direct, g_log_std_direct = actor_loss(mb, pe)
        else:
            mean = outputs[-1].requires_grad_()
            log_std = log_std_param.detach().requires_grad_()
            logp.requires_grad_()
            ratio = torch.exp(logp - mb.logp_old)
            loss, loss_stats = actor_loss(mb, PolicyEval(logp, ratio, mean, log_std))
            loss.backward()
            loss = loss.detach()
            g_logp, g_mean_direct, g_log_std_direct = logp.grad, mean.grad, log_std.grad
        with torch.no_grad():
            if g_logp is None:
                g_logp = torch.zeros_like(logp)
            g_z = g_logp.unsqueeze(-1) * z
            g_mean = g_z * inv_std
            if g_mean_direct is not None:
                g_mean += g_mean_direct
            g_log_std = log_std_param.grad
            torch.sum(g_z * z, 0, out=g_log_std)
            g_log_std -= g_logp.sum()
            if g_log_std_direct is not None:
                g_log_std += g_log_std_direct
            if cfg.entropy_coef:  # the bonus: d entropy / d log_std = 1 per dimension
                loss = loss - cfg.entropy_coef * gaussian_entropy(log_std_param)
                g_log_std -= cfg.entropy_coef
            net.backward_into(outputs, g_mean)
            return torch.stack([*loss_stats.values(), loss]), [*loss_stats, "loss/policy"]

    @torch.no_grad()
    def _clip_critic_heads(self, max_norm: float) -> None:
        """Clip each critic head's gradient norm to ``max_norm`` separately (what
        ``StackedCritics.clip_grad_norm_per_head`` does), in a few kernels on the flat buffer."""
        heads = self.critic_flat.grad.view(1 + self.num_costs, -1)
        norms = torch.linalg.vector_norm(heads, dim=1, keepdim=True)
        if float(norms.max()) + 1e-6 > max_norm:  # else every factor is 1: skip the kernels
            heads.mul_(torch.clamp(max_norm / (norms + 1e-6), max=1.0))

    def ratio_stats(self, batch: Batch) -> dict[str, float]:
        """How far the updated policy moved: ratio min/mean/max and clip fraction over D."""
        ratio = self.evaluate(batch).ratio
        return {
            "policy/ratio_min": float(ratio.min()),
            "policy/ratio_mean": float(ratio.mean()),
            "policy/ratio_max": float(ratio.max()),
            "policy/clip_fraction": float(((ratio - 1.0).abs() > self.config.clip).float().mean()),
        }

    # ---------------------------------------------------------------- end of the epoch
    def finish_epoch(self, context: EpochContext) -> dict[str, float]:
        """Step the actor LR, fold the epoch's observations into the normalizer, report the
        episode statistics and reset the rollout storage for the next epoch."""
        cfg = self.config
        with torch.no_grad():
            log_std = self.actor.log_std
            stats = {
                "policy/entropy": float(gaussian_entropy(log_std)),
                "policy/std": float(torch.exp(log_std).mean()),
                "train/lr_actor": self.actor_optimizer.lr,
            }
        stats.update(self.episode_stats(context))
        self.epoch += 1
        if cfg.lr_decay:
            fraction = max(0.0, 1.0 - self.epoch / self.total_epochs)
            self.actor_optimizer.lr = cfg.actor_lr * fraction
        if cfg.obs_normalize:
            self.normalizer.update(self.buffer.obs.reshape(-1, self.obs_dim))
            self.policy.set_normalizer(*self.normalizer.scale())
        self.buffer.clear()
        self.epoch_episodes = []
        self.policy.invalidate()  # the update changed the actor through its flat buffer
        self.policy.reseed(sampling_seed(self.seed, self.epoch))
        stats["train/epoch"] = float(self.epoch)
        stats["train/env_steps"] = float(self.env_steps)
        return stats

    def episode_stats(self, context: EpochContext) -> dict[str, float]:
        eps = self.epoch_episodes
        stats = {
            "episode/return": self.window.mean_return(),
            "episode/length": self.window.mean_length(),
            "episode/count_epoch": float(len(eps)),
            "episode/return_epoch": float(np.mean([e.ret for e in eps])) if eps else 0.0,
            "episode/length_epoch": float(np.mean([e.length for e in eps])) if eps else 0.0,
            "jc/valid": float(context.jc_valid),
        }
        epoch_cost = np.mean([e.cost for e in eps], 0) if eps else np.zeros(self.num_costs)
        disc_cost = (
            np.mean([e.discounted_cost for e in eps], 0) if eps else np.zeros(self.num_costs)
        )
        for k in range(self.num_costs):
            s = suffix(k, self.num_costs)
            stats[f"episode/cost{s}"] = float(context.jc[k])
            stats[f"episode/cost_epoch{s}"] = float(epoch_cost[k])
            stats[f"episode/cost_discounted_epoch{s}"] = float(disc_cost[k])
            stats[f"jc/used{s}"] = float(context.jc[k])
            stats[f"jc/violation{s}"] = float(context.jc[k] - context.limits[k])
        return stats

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critics": self.critics.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "critic_layout": "head_major",
            "normalizer": self.normalizer.state_dict(),
            "window": self.window.state_dict(),
            "shuffle_rng": self.shuffle_generator.get_state(),
            "epoch": self.epoch,
            "env_steps": self.env_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state saved at an epoch boundary (the rollout buffer is empty there)."""
        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        if state.get("critic_layout") != "head_major":
            # Saved before the critics' flat buffer became head-major: reorder the moments.
            shapes = [p.shape for p in self.critics.parameters()]
            index = parameter_major_index(shapes, 1 + self.num_costs)
            opt = self.critic_optimizer
            opt.exp_avg = [opt.exp_avg[0][index]]
            opt.exp_avg_sq = [opt.exp_avg_sq[0][index]]
        self.normalizer.load_state_dict(state["normalizer"])
        if self.config.obs_normalize and self.normalizer.count:
            self.policy.set_normalizer(*self.normalizer.scale())
        self.window.load_state_dict(state["window"])
        self.shuffle_generator.set_state(state["shuffle_rng"])
        self.epoch, self.env_steps = int(state["epoch"]), int(state["env_steps"])
        self.policy.invalidate()
        self.policy.reseed(sampling_seed(self.seed, self.epoch))
        self.buffer.clear()
        self.epoch_episodes = []


def suffix(k: int, num_costs: int) -> str:
    """Metric-name suffix of constraint ``k``: none for a single cost, ``/k`` otherwise."""
    return "" if num_costs == 1 else f"/{k}"


class Algorithm:
    """The step-driven shell shared by every algorithm; subclasses implement ``update()``.

    ``name`` is the registry key; ``config_class`` the algorithm's config dataclass.
    """

    name: str = ""
    config_class: type[OnPolicyConfig] = OnPolicyConfig
    #: False for single-constraint algorithms (CPO, FOCOPS): K > 1 is rejected.
    multi_constraint: bool = True
    #: False for algorithms that ignore the cost (PPO): the cost critics are not trained.
    uses_cost: bool = True

    def __init__(
        self,
        config: OnPolicyConfig,
        obs_dim: int,
        act_dim: int,
        num_envs: int,
        num_costs: int = 1,
        seed: int = 0,
    ) -> None:
        if not isinstance(config, self.config_class):
            raise TypeError(f"{self.name} needs a {self.config_class.__name__}")
        if num_costs < 1:
            raise ValueError("num_costs must be at least 1")
        if num_costs > 1 and not self.multi_constraint:
            raise ValueError(f"{self.name} supports a single constraint, got K={num_costs}")
        self.config = config
        self.seed = seed
        self.core = OnPolicyCore(
            config, obs_dim, act_dim, num_envs, num_costs, seed, self.uses_cost
        )

    @property
    def policy(self) -> Policy:
        return self.core.policy

    @property
    def epoch(self) -> int:
        return self.core.epoch

    @property
    def epoch_ready(self) -> bool:
        return self.core.epoch_ready

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.core.policy.act(obs, deterministic)

    def record(self, step: Transition) -> list[Episode]:
        return self.core.record(step)

    def update(self) -> dict[str, float]:
        """One epoch's update (the rollout must be complete), returns its statistics.

        Denormal floats are flushed to zero while it runs, on the calling thread (the learner
        node updates on its own thread). Without it, an update whose tensors drift into the
        denormal range (below ~1e-38: the critic's moments and gradients once the cost
        critic has fitted all-zero cost targets) ran 2.4x slower on this CPU
        (bench/RESULTS.md). The mode is switched off again afterwards, so the rollout (MuJoCo,
        numpy) computes the same numbers whichever thread or process it runs in.
        """
        torch.set_flush_denormal(True)
        try:
            start = time.perf_counter()
            stats = self._update()
        finally:
            torch.set_flush_denormal(False)
        stats["time/update"] = time.perf_counter() - start
        return stats

    def _update(self) -> dict[str, float]:
        raise NotImplementedError

    def algorithm_state(self) -> dict[str, Any]:
        """The algorithm's own state (multipliers, slack, …); empty by default."""
        return {}

    def load_algorithm_state(self, state: dict[str, Any]) -> None:
        del state

    def state_dict(self) -> dict[str, Any]:
        return {"core": self.core.state_dict(), "algorithm": self.algorithm_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.core.load_state_dict(state["core"])
        self.load_algorithm_state(state["algorithm"])
