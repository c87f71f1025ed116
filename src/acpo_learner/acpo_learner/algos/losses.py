"""Actor losses: the forms an algorithm's loss takes (:class:`PolicyLoss`, with
:class:`HandActorLoss` for a loss that returns its own gradient) and the PPO-style surrogates
of ``docs/algorithms.md`` §1.1, as differentiable reference functions and with their
closed-form slopes in the ratio."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from acpo_learner.algos.batch import Batch, PolicyEval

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
