"""P3O: Penalized Proximal Policy Optimization, OmniSafe variant (``docs/algorithms.md`` §5).

Zhang, Zhang, Zhong, Yang (2022), "Penalized Proximal Policy Optimization for Safe
Reinforcement Learning". Per minibatch B and constraint k the actor minimises the exact-penalty
objective

    Loss(θ; B) = −S_r(θ; B) + κ Σ_k ReLU(S^cost_k(θ; B) + c_scale (Ĵ_c,k − b_k)),

the ReLU taken on the minibatch mean. **DECISION** (§5): OmniSafe's form by default — plain
(unclipped) cost ratio S^cost = S^plain_c, offset scale c_scale = 1, fixed κ = 20, 10 passes;
``p3o_cost_clip = pessimistic_max`` and ``p3o_offset_scale = 1 − γ`` give the P3O-paper form.
No multiplier state. Epoch order: rollout → Ĵ_c → PPO loop (§1.4) → LR step. Without a
finished episode Ĵ_c is unknown and the offset is taken as 0 (the policy is treated as at the
limit), as ACPO does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.losses import (
    HandGradient,
    PolicyLoss,
    clipped_reward_surrogate,
    clipped_surrogate_and_slope,
    cost_surrogate_and_slope,
    pessimistic_cost_surrogate,
    plain_cost_surrogate,
)
from acpo_learner.algos.metrics import suffix
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.config import option


@dataclass(frozen=True)
class P3OConfig(OnPolicyConfig):
    """P3O hyperparameters (algorithms.md §1.6, §5); the rest as the shared table."""

    update_iters: int = option(10, "maximum passes over the epoch's batch", low=1)
    kappa: float = option(20.0, "fixed penalty weight kappa", low=0.0)
    p3o_cost_clip: str = option(
        "none",
        "cost-ratio clipping ('pessimistic_max' = P3O paper)",
        choices=("none", "pessimistic_max"),
    )
    p3o_offset_scale: float = option(
        1.0, "scale c_scale of J_c - b in the penalty (1 - gamma = P3O paper)", low=0.0
    )


def p3o_actor_loss(
    mb: Batch, pe: PolicyEval, config: P3OConfig, offset: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss_P3O on a minibatch; ``offset`` (K,) = Ĵ_c − b (unscaled)."""
    s_r = clipped_reward_surrogate(pe.ratio, mb.adv_r, config.clip)
    if config.p3o_cost_clip == "pessimistic_max":
        s_cost = pessimistic_cost_surrogate(pe.ratio, mb.adv_c, config.clip)
    else:
        s_cost = plain_cost_surrogate(pe.ratio, mb.adv_c)
    constraint = s_cost + config.p3o_offset_scale * offset  # (K,)
    penalty = config.kappa * torch.relu(constraint)
    loss = -s_r + penalty.sum()
    return loss, p3o_stats(s_r, s_cost, constraint, penalty)


def p3o_loss_and_gradient(
    mb: Batch, pe: PolicyEval, config: P3OConfig, offset: torch.Tensor
) -> HandGradient:
    """:func:`p3o_actor_loss` with its gradient (what the update runs):
    dL/dr_t = κ Σ_k 1[constraint_k > 0] dS^cost_k/dr_t − dS_r/dr_t."""
    s_r, slope_r = clipped_surrogate_and_slope(pe.ratio, mb.adv_r, config.clip)
    pessimistic = config.p3o_cost_clip == "pessimistic_max"
    s_cost, slope_c = cost_surrogate_and_slope(pe.ratio, mb.adv_c, config.clip, pessimistic)
    constraint = s_cost + config.p3o_offset_scale * offset
    active = (constraint > 0).to(constraint.dtype)
    penalty = config.kappa * torch.relu(constraint)
    g_ratio = slope_c @ (config.kappa * active) - slope_r
    stats = p3o_stats(s_r, s_cost, constraint, penalty)
    return penalty.sum() - s_r, stats, g_ratio * pe.ratio, None, None


def p3o_stats(
    s_r: torch.Tensor, s_cost: torch.Tensor, constraint: torch.Tensor, penalty: torch.Tensor
) -> dict[str, torch.Tensor]:
    k = s_cost.shape[0]
    stats = {"p3o/reward_surrogate": s_r.detach()}
    for i in range(k):
        s = suffix(i, k)
        stats[f"p3o/active{s}"] = (constraint[i] > 0).float().detach()
        stats[f"p3o/penalty{s}"] = penalty[i].detach()
        stats[f"p3o/cost_surrogate{s}"] = s_cost[i].detach()
    return stats


class P3O(Algorithm):
    """P3O with K ≥ 1 constraints; ``p3o/active`` averages to the fraction of minibatches
    whose ReLU was active."""

    name = "p3o"
    config_class = P3OConfig

    def __init__(self, config: P3OConfig, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.loss = PolicyLoss(  # consts: the offset Ĵ_c − b (K,)
            lambda mb, pe, offset: p3o_actor_loss(mb, pe, config, offset),
            lambda mb, pe, offset: p3o_loss_and_gradient(mb, pe, config, offset),
        )

    def _update(self) -> dict[str, float]:
        core = self.core
        # §5: rollout done; Ĵ_c from the window; PPO loop with Loss_P3O.
        ctx = core.context()
        offset = (ctx.jc - ctx.limits) if ctx.jc_valid else np.zeros_like(ctx.jc)
        offset_t = torch.as_tensor(offset, dtype=torch.float32)
        batch, stats = core.prepare_batch()

        stats.update(core.policy_loop(batch, self.loss, consts=(offset_t,)))
        stats["p3o/offset_unknown"] = float(not ctx.jc_valid)
        stats.update(core.finish_epoch(ctx))
        return stats
