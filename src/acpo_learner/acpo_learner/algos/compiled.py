"""The minibatch step as one compiled program (``grad_backend = 'compiled'``).

One step of the PPO loop (algorithms.md §1.4) on a minibatch: both critics' MSE + L2 and
the actor's loss, their gradients by autograd (``torch.func.grad``), per-head and joint
gradient-norm clipping and Adam, traced once and compiled by ``torch.compile`` (inductor,
C++ wrapper) into a single program. The loss is the algorithm's differentiable reference form
(the same function the ``autograd`` backend differentiates); nothing here is hand-derived
calculus. For the 64-64 networks of the spec every operator is small, and an eager step spends
most of its time in Python and operator dispatch between ~100 tiny kernels; the compiled step
runs the same arithmetic as ~25 fused kernels and matrix products (``bench/RESULTS.md``).

Numerically the result equals the eager backends' to float rounding (the fused kernels sum in
another order); ``tests/learner/test_grad_backends.py`` compares whole updates.

One call runs :data:`STEPS_PER_CALL` consecutive minibatch steps of a pass, unrolled. The
program is specialised on the group's shape and on the static configuration; per-epoch values
(ACPO's shift, a multiplier) are tensor inputs, so an epoch never recompiles. The minibatches
left over at the end of a pass (fewer than a group, or its short last one) run eagerly on the
same reference loss (``OnPolicyCore.policy_loop``): a learner compiles one program.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import types
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.losses import PolicyLoss
from acpo_learner.core import heap
from acpo_learner.core.networks import gaussian_entropy, gaussian_log_prob

if TYPE_CHECKING:  # on_policy_core imports this module
    from acpo_learner.algos.on_policy_core import OnPolicyCore

LOGGER = logging.getLogger("acpo_learner")

BACKENDS = ("auto", "compiled", "hand", "autograd")
#: Overrides what ``grad_backend = 'auto'`` resolves to (the test suite sets ``hand``: it
#: builds hundreds of short-lived learners, each of which would otherwise compile).
BACKEND_ENV = "ACPO_GRAD_BACKEND"


def resolve_backend(name: str) -> str:
    """``auto`` -> ``$ACPO_GRAD_BACKEND`` if set, else ``compiled``; others unchanged."""
    if name != "auto":
        return name
    chosen = os.environ.get(BACKEND_ENV, "compiled") or "compiled"
    if chosen not in BACKENDS[1:]:
        raise ValueError(f"{BACKEND_ENV}={chosen!r} is not one of {BACKENDS[1:]}")
    return chosen


#: Minibatch steps per call of the compiled program (unrolled in it). Each call also costs
#: dynamo's dispatch, the flattening of its arguments and the copy-back of the mutated
#: buffers, ~15 % of a 128-row critic step; a group pays them once.
STEPS_PER_CALL = 4


def minibatch_groups(minibatches: Iterable[Batch], size: int) -> Iterator[tuple[Batch, ...]]:
    """Consecutive minibatches in groups of ``size`` of equal rows; those left over (the last,
    shorter minibatch of a pass, or fewer than ``size`` full ones) one at a time."""
    pending: list[Batch] = []
    for mb in minibatches:
        if pending and mb.size != pending[0].size:
            yield from ((x,) for x in pending)
            pending = []
        pending.append(mb)
        if len(pending) == size:
            yield tuple(pending)
            pending = []
    yield from ((x,) for x in pending)


def _views(flat: torch.Tensor, shapes: Sequence[torch.Size], heads: int) -> list[torch.Tensor]:
    """The parameters packed by ``optim.flatten_parameters(params, heads)`` as views of
    ``flat`` (head-major when ``heads > 1``)."""
    out, offset = [], 0
    if heads == 1:
        for shape in shapes:
            n = math.prod(shape)
            out.append(flat[offset : offset + n].view(shape))
            offset += n
        return out
    table = flat.view(heads, -1)
    for shape in shapes:
        n = math.prod(shape) // heads
        out.append(table[:, offset : offset + n].reshape(shape))
        offset += n
    return out


def _positions(params) -> dict[int, int]:
    return {id(p): i for i, p in enumerate(params)}


def _mlp(weights, biases, x: torch.Tensor) -> torch.Tensor:
    linear = torch.baddbmm if x.dim() == 3 else torch.addmm
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
        x = linear(b, x, w)
        if i < last:
            x = torch.tanh(x)
    return x


def _adam(
    param: torch.Tensor,
    grad: torch.Tensor,
    exp_avg: torch.Tensor,
    exp_avg_sq: torch.Tensor,
    hyper: torch.Tensor,
    betas: tuple[float, float],
    eps: float,
) -> None:
    """``torch._fused_adam_``'s arithmetic; ``hyper = (lr / bc1, sqrt(bc2))`` of this step."""
    beta1, beta2 = betas
    exp_avg.mul_(beta1).add_(grad, alpha=1.0 - beta1)
    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
    denom = (exp_avg_sq.sqrt() / hyper[1]).add_(eps)
    param.sub_(hyper[0] * exp_avg / denom)


def _own_code(fn: Callable) -> Callable:
    """``fn`` with a code object of its own. Dynamo keeps its compiled programs, and counts
    them against its recompile limit (8), per code object: without this, every learner of a
    process (a re-configured learner node, a test module) would add its up to three programs
    to those of the learners before it, and the ninth would fall back to ``hand``. With it, each
    learner's programs are its own, and are freed with it."""
    return types.FunctionType(
        fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__
    )


class CompileUnavailable(RuntimeError):
    """torch.compile failed on this machine (no C++ toolchain, an unsupported operator)."""


class CompiledStep:
    """The compiled minibatch step of one learner core for one :class:`PolicyLoss`."""

    def __init__(self, core: OnPolicyCore, loss: PolicyLoss | None, train_actor: bool) -> None:
        cfg = core.config
        self.core = core
        actor_shapes = [p.shape for p in core.actor.parameters()]
        critic_shapes = [p.shape for p in core.critics.parameters()]
        heads = 1 + core.num_costs
        # Where each layer's tensors sit in the flat buffers (parameters() order).
        a_pos = _positions(core.actor.parameters())
        a_w = [a_pos[id(p)] for p in core.actor.mean_net.weights]
        a_b = [a_pos[id(p)] for p in core.actor.mean_net.biases]
        a_ls = a_pos[id(core.actor.log_std)]
        c_pos = _positions(core.critics.parameters())
        c_w = [c_pos[id(p)] for p in core.critics.weights]
        c_b = [c_pos[id(p)] for p in core.critics.biases]
        mask = core.critic_mask.clone()
        max_norm, l2, entropy_coef = cfg.max_grad_norm, cfg.critic_l2, cfg.entropy_coef
        a_opt, c_opt = core.actor_optimizer, core.critic_optimizer
        a_betas, a_eps, c_betas, c_eps = a_opt.betas, a_opt.eps, c_opt.betas, c_opt.eps
        reference = loss.reference if loss is not None else None

        def one_step(
            buffers: tuple[torch.Tensor, ...],
            a_hyper: torch.Tensor,
            c_hyper: torch.Tensor,
            mb: Batch,
            consts: tuple[torch.Tensor, ...],
        ) -> tuple[torch.Tensor | None, torch.Tensor]:
            # The flat parameters and the Adam moments, updated in place.
            actor_flat, critic_flat, a_m, a_v, c_m, c_v = buffers

            # Critics: Σ_heads trained MSE (each head's parameters see only its own term),
            # + critic_l2 Σ param² per trained head; per-head clipping; Adam.
            def critic_objective(flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                params = _views(flat, critic_shapes, heads)
                x = mb.obs.unsqueeze(0).expand(heads, *mb.obs.shape)
                weights, biases = [params[i] for i in c_w], [params[i] for i in c_b]
                values = _mlp(weights, biases, x).squeeze(-1)
                err = values - mb.target_v.T
                mse = (err * err).mean(1)
                return (mse * mask).sum(), mse.detach()

            c_grad, mse = torch.func.grad(critic_objective, has_aux=True)(critic_flat)
            c_table = c_grad.view(heads, -1) + (2.0 * l2) * critic_flat.view(heads, -1) * (
                mask.unsqueeze(1)
            )
            norms = torch.linalg.vector_norm(c_table, dim=1, keepdim=True)
            c_table = c_table * torch.clamp(max_norm / (norms + 1e-6), max=1.0)
            _adam(critic_flat, c_table.view(-1), c_m, c_v, c_hyper, c_betas, c_eps)
            if reference is None:
                return None, mse

            # Actor: the algorithm's reference loss through autograd; joint clipping; Adam.
            def actor_objective(
                flat: torch.Tensor,
            ) -> tuple[torch.Tensor, tuple[torch.Tensor, dict[str, torch.Tensor]]]:
                params = _views(flat, actor_shapes, 1)
                mean = _mlp([params[i] for i in a_w], [params[i] for i in a_b], mb.obs)
                log_std = params[a_ls]
                logp = gaussian_log_prob(mb.act, mean, log_std)
                ratio = torch.exp(logp - mb.logp_old)
                value, stats = reference(mb, PolicyEval(logp, ratio, mean, log_std), *consts)
                if entropy_coef:
                    value = value - entropy_coef * gaussian_entropy(log_std)
                return value, (value.detach(), stats)

            a_grad, (value, stats) = torch.func.grad(actor_objective, has_aux=True)(actor_flat)
            total = torch.linalg.vector_norm(a_grad)
            a_grad = a_grad * torch.clamp(max_norm / (total + 1e-6), max=1.0)
            _adam(actor_flat, a_grad, a_m, a_v, a_hyper, a_betas, a_eps)
            return torch.stack([*stats.values(), value]), mse

        def steps(
            buffers: tuple[torch.Tensor, ...],
            a_hyper: torch.Tensor,
            c_hyper: torch.Tensor,
            group: tuple[Batch, ...],
            consts: tuple[torch.Tensor, ...],
        ) -> tuple[torch.Tensor | None, torch.Tensor]:
            # The minibatches of a group one after the other, unrolled: row k of the Adam
            # scalars is the k-th step's.
            rows, mses = [], []
            for k, mb in enumerate(group):
                row, mse = one_step(buffers, a_hyper[k], c_hyper[k], mb, consts)
                rows.append(row)
                mses.append(mse)
            stats = None if rows[0] is None else torch.stack(rows)
            return stats, torch.stack(mses)

        self._step: Callable = torch.compile(
            _own_code(steps), fullgraph=True, dynamic=False, options={"cpp_wrapper": True}
        )
        self.train_actor = train_actor and reference is not None
        self.reference = reference
        #: The group shapes (minibatches, rows each) whose program compiled and ran.
        self.verified: set[tuple[int, int]] = set()
        self.keys: list[str] = []  # names of the stacked actor statistics
        # Per group size, each step's Adam scalars (actor, critics) and numpy views of them,
        # through which they are written in place (no operator call).
        self._hyper: dict[int, tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]] = {}

    @staticmethod
    def _advance(optimizer, view) -> None:
        """Advance an :class:`~acpo_learner.core.optim.Adam`'s step count and write its
        step's ``(lr / bc1, sqrt(bc2))`` for :func:`_adam` into ``view``."""
        optimizer.step_count += 1
        beta1, beta2 = optimizer.betas
        view[0] = optimizer.lr / (1.0 - beta1**optimizer.step_count)
        view[1] = math.sqrt(1.0 - beta2**optimizer.step_count)

    def _hyper_of(self, size: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
        if size not in self._hyper:
            a_hyper, c_hyper = torch.zeros(size, 2), torch.zeros(size, 2)
            self._hyper[size] = (a_hyper, c_hyper, a_hyper.numpy(), c_hyper.numpy())
        return self._hyper[size]

    def _stat_keys(self, mb: Batch, consts: tuple[torch.Tensor, ...]) -> list[str]:
        """The names of the reference loss's statistics (one eager evaluation, once)."""
        with torch.no_grad():
            mean, log_std = self.core.actor(mb.obs)
            logp = gaussian_log_prob(mb.act, mean, log_std)
            pe = PolicyEval(logp, torch.exp(logp - mb.logp_old), mean, log_std)
            _, stats = self.reference(mb, pe, *consts)
        return [*stats, "loss/policy"]

    def __call__(
        self, group: Sequence[Batch], consts: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor | None, list[str], torch.Tensor]:
        """The steps of ``group`` (minibatches of equal size), in order, in one call; returns
        the actor statistics stacked per minibatch ``(len(group), S)`` (None without an actor
        step), their names, and each minibatch's critic-head MSEs ``(len(group), heads)``."""
        core = self.core
        a_opt, c_opt = core.actor_optimizer, core.critic_optimizer
        group = tuple(group)
        if self.train_actor and not self.keys:
            self.keys = self._stat_keys(group[0], consts)
        a_hyper, c_hyper, a_view, c_view = self._hyper_of(len(group))
        for k in range(len(group)):
            self._advance(c_opt, c_view[k])
            if self.train_actor:
                self._advance(a_opt, a_view[k])
        buffers = (core.actor_flat, core.critic_flat, a_opt.exp_avg[0], a_opt.exp_avg_sq[0])
        buffers += (c_opt.exp_avg[0], c_opt.exp_avg_sq[0])
        args = (buffers, a_hyper, c_hyper, group, tuple(consts))
        shape = (len(group), group[0].size)
        if shape in self.verified:
            stats, mse = self._step(*args)
        else:
            try:  # compilation happens here, before any state is touched
                stats, mse = self._compile_and_run(args)
            except Exception as error:
                c_opt.step_count -= len(group)
                if self.train_actor:
                    a_opt.step_count -= len(group)
                raise CompileUnavailable(_summary(error)) from error
            self.verified.add(shape)
        return stats, self.keys, mse

    def _compile_and_run(self, args: tuple) -> tuple[torch.Tensor, torch.Tensor]:
        """The first call. The shared on-disk inductor cache can hold a damaged library
        (measured: a truncated ``.so``, "file too short", left by two processes compiling the
        same program at once), which every later process would load again: if loading one
        fails, it is removed and the step compiled once more."""
        with heap.compiling(), _unprofiled_guards():
            try:
                return self._step(*args)
            except Exception as error:
                damaged = _damaged_library(error)
                if damaged is None:
                    raise
                LOGGER.warning(
                    "torch.compile: the inductor cache holds a damaged library (%s); removing "
                    "it and compiling again",
                    _summary(error),
                )
                damaged.unlink(missing_ok=True)
                torch._dynamo.reset()
                return self._step(*args)


@contextlib.contextmanager
def _unprofiled_guards() -> Iterator[None]:
    """Dynamo without its guard-latency profile. After building a program's guards, torch
    2.13 times one evaluation of them, for a log line and a compile metric, after evicting the
    CPU caches by writing a buffer of the last-level cache's size: 32 MB on a 32 MiB L3, the
    training process's peak resident set (``bench/RESULTS.md``). The guards themselves are
    built and checked as before; a torch without the function is left as it is."""
    import torch._dynamo.guards as guards

    profile = getattr(guards, "profile_guard_manager", None)
    if profile is None:
        yield
        return
    guards.profile_guard_manager = _no_profile
    try:
        yield
    finally:
        guards.profile_guard_manager = profile


def _no_profile(*_args: object, **_kwargs: object) -> float:
    return 0.0


def _damaged_library(error: Exception) -> Path | None:
    """The cached shared library a compile error says could not be loaded, if it lies in the
    inductor cache directory (nothing else is ever removed)."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    root = Path(cache_dir()).resolve()
    for match in re.finditer(r"(/\S+\.so): ", str(error)):
        path = Path(match.group(1)).resolve()
        if root in path.parents and path.is_file():
            return path
    return None


def _summary(error: Exception) -> str:
    """The first line of a compile error and the line with its cause (inductor puts it
    after the first, before a hint to set TORCHDYNAMO_VERBOSE)."""
    lines = [x for x in str(error).splitlines() if x.strip() and not x.startswith("Set TORCH")]
    lines = lines or [repr(error)]
    text = lines[0] if len(lines) == 1 else f"{lines[0]} {lines[-1]}"
    return text[:300]
