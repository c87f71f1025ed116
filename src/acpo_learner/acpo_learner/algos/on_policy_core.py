"""The on-policy machinery every algorithm shares: rollout storage, the epoch batch (GAE,
advantage post-processing), the PPO-style update loop, the actor's and critics' gradients,
the episode statistics and the checkpointed state.

``docs/algorithms.md`` §1 is the specification. An algorithm module (``acpo.py``, …) owns an
:class:`OnPolicyCore` and writes its ``update()`` as the order of operations of its spec
section, calling :meth:`OnPolicyCore.prepare_batch`, :meth:`OnPolicyCore.policy_loop` with its
own pure actor loss, and :meth:`OnPolicyCore.finish_epoch`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from acpo_learner.algos.batch import Batch, EpochContext, PolicyEval
from acpo_learner.algos.compiled import (
    STEPS_PER_CALL,
    CompiledStep,
    CompileUnavailable,
    minibatch_groups,
    resolve_backend,
)
from acpo_learner.algos.losses import ActorLoss, HandActorLoss, PolicyLoss
from acpo_learner.algos.metrics import suffix
from acpo_learner.algos.on_policy_config import OnPolicyConfig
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
from acpo_learner.core.optim import Adam, clip_grad_norm_, flatten_parameters
from acpo_learner.core.policy import Policy, sampling_seed
from acpo_msgs_py.transition import TransitionSpec

LOGGER = logging.getLogger("acpo_learner")

#: Rows per block when the critics evaluate the epoch's observations in
#: :meth:`OnPolicyCore.prepare_batch` (2 heads × 4 096 × 64 floats: 2 MiB per layer,
#: against 20 MiB for HalfCheetah's 40 000 observations at once), and when the actor
#: evaluates the batch (:meth:`OnPolicyCore.actor_on`).
EVAL_BLOCK_ROWS = 4096


@torch.no_grad()
def in_blocks(
    fn: Callable[[torch.Tensor], torch.Tensor], rows: torch.Tensor, out: torch.Tensor, dim: int
) -> torch.Tensor:
    """``fn`` on ``rows`` in blocks of :data:`EVAL_BLOCK_ROWS`, each block's result written
    into ``out`` (whose axis ``dim`` runs over the rows), which is returned.

    Written in place rather than concatenated: a block's activations are freed before the
    next block's are allocated, and nothing else is, so every block reuses the same heap
    memory. With the blocks' small results kept alive between them, each new block took
    fresh pages instead: the critics' 10 blocks of an epoch grew the resident set by 2-4 MiB
    each, and after a cold compilation that transient set the run's peak (``bench/RESULTS.md``).
    """
    for start in range(0, len(rows), EVAL_BLOCK_ROWS):
        block = rows[start : start + EVAL_BLOCK_ROWS]
        out.narrow(dim, start, len(block)).copy_(fn(block))
    return out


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
        #: The shapes ``record()`` and ``record_block()`` check (acpo_msgs_py.transition).
        self.transition_spec = TransitionSpec(obs_dim, act_dim, num_costs)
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
        self.transition_spec.check_shapes(step, self.num_envs)
        return self._filed(self.buffer.add(step), 1)

    def record_block(self, block: Mapping[str, np.ndarray]) -> list[Episode]:
        """Store ``T`` consecutive vector steps at once (``{field: (T, N, ...)}``): the same
        buffer, episodes and counts as ``T`` calls of :meth:`record`. All or nothing."""
        steps = len(block["obs"])
        self.transition_spec.check_shapes(block, steps, self.num_envs)
        return self._filed(self.buffer.add_block(block), steps)

    def _filed(self, finished: list[Episode], steps: int) -> list[Episode]:
        for episode in finished:
            self.window.add(episode)
        self.epoch_episodes.extend(finished)
        self.env_steps += steps * self.num_envs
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
        # In blocks of rows: the same values (a row's value depends on that row alone; bit for
        # bit unless a block has only a handful of rows, which another matrix-product kernel
        # rounds differently) without the whole batch's (H, 2TN, 64) activations at once, the
        # largest transient of an epoch.
        values = obs.new_empty(1 + k, 2 * t * n)
        in_blocks(self.critics, obs, values[:, : t * n], dim=1)
        in_blocks(self.critics, next_obs, values[:, t * n :], dim=1)
        values = values.T.double().numpy()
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
        mean_old, log_std_old = self.actor_on(obs)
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
    def actor_on(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's ``(mean, log_std)`` on a whole batch of states, no gradient, in blocks
        of :data:`EVAL_BLOCK_ROWS` rows as the critics' values in :meth:`prepare_batch`: the
        same values, without the whole batch's hidden activations at once."""
        mean = obs.new_empty(len(obs), self.act_dim)
        return in_blocks(self.actor.mean_net, obs, mean, dim=0), self.actor.log_std

    @torch.no_grad()
    def evaluate(self, batch: Batch) -> PolicyEval:
        """The current policy on the whole batch (no gradient)."""
        mean, log_std = self.actor_on(batch.obs)
        logp = gaussian_log_prob(batch.act, mean, log_std)
        return PolicyEval(logp, torch.exp(logp - batch.logp_old), mean, log_std)

    @torch.no_grad()
    def kl_old_new(self, batch: Batch) -> float:
        """KL_D: mean over states of KL(pi_old || pi_theta), summed over action dims (§1.1)."""
        mean, log_std = self.actor_on(batch.obs)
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
                # With the compiled step, the minibatches left over run eagerly on the same
                # reference loss (autograd), so that the names of its statistics and their
                # order are the compiled program's.
                eager = "autograd" if compiled is not None else self.grad_backend
                step_loss = actor_loss.eager(eager, pass_consts)
            shuffled = batch.select(torch.randperm(size, generator=self.shuffle_generator))
            # Dynamo checks each call's guards (no skip_guard_eval_unsafe stance after the first
            # pass: it costs nothing measurable, and under it any Python signal handler that
            # ran inside a compiled call was a forbidden recompilation, a crash).
            per_call = 1 if compiled is None else STEPS_PER_CALL
            for group in minibatch_groups(shuffled.minibatches(bs), per_call):
                minibatches += len(group)
                # Only whole groups run compiled: one program per learner. The few left over
                # at a pass's end (its short last minibatch: 20 000 = 312 x 64 + 32 rows) run
                # eagerly, ~1 ms each, instead of compiling a program of their own (10-25 s of
                # the first epoch per shape, bench/RESULTS.md).
                if compiled is not None and len(group) == per_call:
                    try:
                        row, keys, mse = compiled(group, pass_consts)
                    except CompileUnavailable as error:
                        LOGGER.warning("torch.compile failed (%s); using grad_backend=hand", error)
                        self._grad_backend, compiled = "hand", None
                        if isinstance(actor_loss, PolicyLoss):
                            step_loss = actor_loss.eager("hand", pass_consts)
                    else:
                        mse_rows.append(mse)
                        if row is not None:
                            rows.append(row)
                        continue
                for mb in group:
                    mse_rows.append(self._critic_step(mb).unsqueeze(0))
                    if train_actor:
                        row, keys = self._actor_step(mb, step_loss)
                        rows.append(row.unsqueeze(0))
            passes = pass_index + 1
            if train_actor:
                kl = self.kl_old_new(batch)
                if cfg.kl_early_stop and kl > cfg.target_kl:
                    stopped = True
                    break
            if on_pass_end is not None:
                on_pass_end(pass_index)
        stats: dict[str, float] = {}
        if rows:  # (minibatches, S) and (minibatches, heads), in the order of the steps
            stats.update(zip(keys, (torch.cat(rows).sum(0) / minibatches).tolist(), strict=True))
        mse_mean = torch.cat(mse_rows).mean(0)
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
            # Nothing reads this marker now (the moments are head-major); it stays because
            # earlier builds reorder the critics' moments of a checkpoint that lacks it.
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
