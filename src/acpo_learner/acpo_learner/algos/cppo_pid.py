"""CPPOPID: PID-Lagrangian PPO, OmniSafe variant (``docs/algorithms.md`` §4).

Stooke, Achiam & Abbeel (2020), "Responsive Safety in Reinforcement Learning by PID Lagrangian
Methods". Once per epoch, before the policy loop, with e = Ĵ_c − b per constraint, the
positional PID of :class:`~acpo_learner.algos.lagrange.PIDLagrange` sets

    λ = max(0, K_p P + I + K_d D),  P = EMA_α_p(e),  I = max(0, I + K_i e),
    D = max(0, J̄ − J̄_{d_delay updates ago}),  J̄ = EMA_α_d(Ĵ_c),

and the actor minimises the PPO-Lag loss on Â^L = (Â − Σ_k λ_k Â^c_k) / (1 + Σ_k λ_k)
(always this combination, whatever ``sum_norm``/``diff_norm`` say, as in OmniSafe).
Epoch order: rollout → Ĵ_c → PID update → PPO loop (§1.4) → LR step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.lagrange import PIDLagrange
from acpo_learner.algos.metrics import suffix
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.algos.ppo_lag import combined_advantage_policy_loss, with_combined_advantage
from acpo_learner.config import option


@dataclass(frozen=True)
class CPPOPIDConfig(OnPolicyConfig):
    """CPPOPID hyperparameters (algorithms.md §1.6, §4); the rest as the shared table."""

    pid_kp: float = option(0.1, "proportional gain K_p", low=0.0)
    pid_ki: float = option(0.01, "integral gain K_i", low=0.0)
    pid_kd: float = option(0.01, "derivative gain K_d", low=0.0)
    pid_d_delay: int = option(10, "updates between the compared EMA cost levels of D", low=1)
    pid_p_ema_alpha: float = option(0.95, "EMA weight alpha_p of the error", low=0.0, high=1.0)
    pid_d_ema_alpha: float = option(
        0.95, "EMA weight alpha_d of the cost level", low=0.0, high=1.0
    )
    pid_i_init: float = option(
        0.001, "initial integral I_0 (OmniSafe lagrangian_multiplier_init)", low=0.0
    )
    sum_norm: bool = option(True, "OmniSafe sum_norm (true leaves penalty_max inactive)")
    diff_norm: bool = option(False, "OmniSafe diff_norm: clamp I and lambda to at most 1")
    penalty_max: float = option(
        100.0, "upper bound of lambda, applied only if neither sum_norm nor diff_norm", low=0.0
    )


class CPPOPID(Algorithm):
    """PID-Lagrangian PPO with K ≥ 1 constraints, one PID controller state each."""

    name = "cppo_pid"
    config_class = CPPOPIDConfig

    def __init__(self, config: CPPOPIDConfig, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.pid = PIDLagrange(
            self.core.num_costs,
            kp=config.pid_kp,
            ki=config.pid_ki,
            kd=config.pid_kd,
            d_delay=config.pid_d_delay,
            alpha_p=config.pid_p_ema_alpha,
            alpha_d=config.pid_d_ema_alpha,
            i_init=config.pid_i_init,
            sum_norm=config.sum_norm,
            diff_norm=config.diff_norm,
            penalty_max=config.penalty_max,
        )
        self.loss = combined_advantage_policy_loss(config.clip)  # = lagrangian_actor_loss

    def _update(self) -> dict[str, float]:
        core = self.core
        # §4: rollout done; Ĵ_c from the window; PID steps 1–4 (skipped without an episode).
        ctx = core.context()
        if ctx.jc_valid:
            self.pid.update(ctx.jc, ctx.limits)
        lam = self.pid.value
        lam_t = torch.as_tensor(lam, dtype=torch.float32)
        batch, stats = core.prepare_batch()
        stats.update(core.policy_loop(with_combined_advantage(batch, lam_t), self.loss))
        stats["lagrange/skipped"] = float(not ctx.jc_valid)
        error = ctx.jc - ctx.limits
        k = core.num_costs
        for i in range(k):
            s = suffix(i, k)
            stats[f"lagrange/lambda{s}"] = float(lam[i])
            stats[f"pid/p{s}"] = float(self.pid.proportional[i])
            stats[f"pid/i{s}"] = float(self.pid.integral[i])
            stats[f"pid/d{s}"] = float(self.pid.derivative[i])
            stats[f"pid/error{s}"] = float(error[i])
        stats.update(core.finish_epoch(ctx))
        return stats

    def algorithm_state(self) -> dict[str, Any]:
        return {"pid": self.pid.state_dict()}

    def load_algorithm_state(self, state: dict[str, Any]) -> None:
        self.pid.load_state_dict(state["pid"])
