"""PPO-Lag: Lagrangian PPO, OmniSafe variant (``docs/algorithms.md`` §3).

Ray, Achiam & Amodei (2019), "Benchmarking Safe Exploration in Deep Reinforcement Learning";
OmniSafe's ``PPOLag``. Once per epoch, before the policy loop, each multiplier takes one Adam
step (lr 0.035) on ℓ(λ) = −λ(Ĵ_c − b) and is projected onto [0, ∞). The actor then minimises a
single PPO clip on the combined advantage

    Â^L = (Â − Σ_k λ_k Â^c_k) / (1 + Σ_k λ_k),
    Loss(θ; B) = −mean_B min(r_t Â^L_t, clip(r_t, 1 − ε, 1 + ε) Â^L_t),

whose gradient inside the clip range is (−∇S_r + Σ_k λ_k ∇S^plain_c,k) / (1 + Σ_k λ_k).
Epoch order: rollout → Ĵ_c → λ step → PPO loop (§1.4) → LR step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.lagrange import Lagrange, combined_advantage
from acpo_learner.algos.losses import (
    HandActorLoss,
    PolicyLoss,
    clipped_reward_surrogate,
    clipped_surrogate_hand_loss,
)
from acpo_learner.algos.metrics import suffix
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.config import option


@dataclass(frozen=True)
class PPOLagConfig(OnPolicyConfig):
    """PPO-Lag hyperparameters (algorithms.md §1.6, §3); the rest as the shared table."""

    lambda_init: float = option(0.001, "initial multiplier lambda_0", low=0.0)
    lambda_lr: float = option(0.035, "multiplier learning rate", low=0.0)
    lambda_optimizer: str = option(
        "adam",
        "multiplier optimizer ('sgd' = plain lambda += lr (J_c - b), SafePO #69)",
        choices=Lagrange.OPTIMIZERS,
    )


def lagrangian_actor_loss(
    mb: Batch, pe: PolicyEval, clip: float, lam: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """−S(θ; B) on the combined advantage Â^L, ``lam (K,)`` fixed during the loop (§3).

    One PPO clip on Â^L (there is no separate cost clip); shared with CPPOPID (§4).
    """
    return clipped_advantage_loss(pe, combined_advantage(mb.adv_r, mb.adv_c, lam), clip)


def clipped_advantage_loss(
    pe: PolicyEval, adv: torch.Tensor, clip: float
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """−S(θ; B) on a given per-sample advantage (the combined Â^L of the minibatch),
    differentiable (the reference form)."""
    surrogate = clipped_reward_surrogate(pe.ratio, adv, clip)
    return -surrogate, {"lagrange/surrogate": surrogate.detach()}


def clipped_advantage_hand_loss(clip: float) -> HandActorLoss:
    """:func:`clipped_advantage_loss` on ``mb.adv_r`` with its gradient, for the batch of
    :func:`with_combined_advantage` (what PPO-Lag's and CPPOPID's updates run)."""
    return clipped_surrogate_hand_loss(clip, "lagrange/surrogate")


def combined_advantage_policy_loss(clip: float) -> PolicyLoss:
    """:func:`clipped_advantage_loss` on ``mb.adv_r`` (holding Â^L, see
    :func:`with_combined_advantage`) and its hand form: PPO-Lag's and CPPOPID's loop loss."""
    return PolicyLoss(
        lambda mb, pe: clipped_advantage_loss(pe, mb.adv_r, clip),
        clipped_advantage_hand_loss(clip).fn,
    )


def with_combined_advantage(batch: Batch, lam: torch.Tensor) -> Batch:
    """The epoch's batch with Â^L in the reward-advantage slot, computed once: λ is fixed
    during the policy loop (OmniSafe also forms it before splitting into minibatches), so the
    loop's minibatches need only :func:`clipped_advantage_loss` on ``mb.adv_r``."""
    return batch._replace(adv_r=combined_advantage(batch.adv_r, batch.adv_c, lam))


class PPOLag(Algorithm):
    """PPO-Lag with K ≥ 1 constraints, one Adam-driven multiplier each."""

    name = "ppo_lag"
    config_class = PPOLagConfig

    def __init__(self, config: PPOLagConfig, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.multiplier = Lagrange(
            self.core.num_costs, config.lambda_init, config.lambda_lr, config.lambda_optimizer
        )
        self.loss = combined_advantage_policy_loss(config.clip)  # = lagrangian_actor_loss

    def _update(self) -> dict[str, float]:
        core = self.core
        # §3: rollout done; Ĵ_c from the window; λ step (skipped without a finished episode).
        ctx = core.context()
        if ctx.jc_valid:
            self.multiplier.update(ctx.jc - ctx.limits)
        lam = self.multiplier.value
        lam_t = torch.as_tensor(lam, dtype=torch.float32)
        batch, stats = core.prepare_batch()
        stats.update(core.policy_loop(with_combined_advantage(batch, lam_t), self.loss))
        stats["lagrange/skipped"] = float(not ctx.jc_valid)
        for i in range(core.num_costs):
            stats[f"lagrange/lambda{suffix(i, core.num_costs)}"] = float(lam[i])
        stats.update(core.finish_epoch(ctx))  # logs jc/violation = Ĵ_c − b
        return stats

    def algorithm_state(self) -> dict[str, Any]:
        return {"multiplier": self.multiplier.state_dict()}

    def load_algorithm_state(self, state: dict[str, Any]) -> None:
        self.multiplier.load_state_dict(state["multiplier"])
