"""PPO: the unconstrained reference (``docs/algorithms.md`` §8).

Schulman et al. (2017), "Proximal Policy Optimization Algorithms". The actor maximises the
clipped surrogate

    S_r(θ; B) = mean_B min(r_t Â_t, clip(r_t, 1 − ε, 1 + ε) Â_t),

i.e. minimises Loss = −S_r, in the shared PPO loop (§1.4: 40 passes, KL early stop 0.02). The
cost is ignored by the update (its critics are not trained) but EpCost is still logged.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.losses import (
    HandActorLoss,
    PolicyLoss,
    clipped_reward_surrogate,
    clipped_surrogate_hand_loss,
)
from acpo_learner.algos.on_policy_config import OnPolicyConfig


@dataclass(frozen=True)
class PPOConfig(OnPolicyConfig):
    """PPO hyperparameters: exactly the shared table of algorithms.md §1.6."""


def ppo_actor_loss(
    mb: Batch, pe: PolicyEval, clip: float
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss_PPO = −S_r(θ; B) on a minibatch (differentiable reference form)."""
    s_r = clipped_reward_surrogate(pe.ratio, mb.adv_r, clip)
    return -s_r, {"ppo/reward_surrogate": s_r.detach()}


def ppo_hand_loss(clip: float) -> HandActorLoss:
    """:func:`ppo_actor_loss` with its gradient (what the update runs)."""
    return clipped_surrogate_hand_loss(clip, "ppo/reward_surrogate")


def ppo_policy_loss(clip: float) -> PolicyLoss:
    """:func:`ppo_actor_loss` and its hand form, for the PPO loop."""
    return PolicyLoss(lambda mb, pe: ppo_actor_loss(mb, pe, clip), ppo_hand_loss(clip).fn)


class PPO(Algorithm):
    """Unconstrained PPO; ``uses_cost = False`` keeps the cost critics untrained."""

    name = "ppo"
    config_class = PPOConfig
    uses_cost = False

    def __init__(self, config: PPOConfig, *args, **kwargs) -> None:
        super().__init__(config, *args, **kwargs)
        self.loss = ppo_policy_loss(config.clip)

    def _update(self) -> dict[str, float]:
        core = self.core
        # §8: rollout done → batch → PPO loop with −S_r → LR step.
        ctx = core.context()
        batch, stats = core.prepare_batch()
        stats.update(core.policy_loop(batch, self.loss))
        stats.update(core.finish_epoch(ctx))
        return stats
