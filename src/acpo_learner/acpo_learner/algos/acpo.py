"""ACPO: Augmented Constraint Policy Optimization (``docs/algorithms.md`` §2).

Paper: "Augmented Policy Optimization for Safe Reinforcement Learning" (ICLR 2024 submission).
Per constraint k, with the linearized constraint value on a minibatch B

    L_c(θ; B) = κ_s S_c(θ; B) + (Ĵ_c − b),

the actor minimises the scaled-ADMM augmented Lagrangian (§2.2)

    Loss(θ; B) = −κ_s S_r(θ; B) + Σ_k ρ/2 (L_c,k(θ; B) + ξ_k + λ_k/ρ)²

(square of the minibatch mean; S_r the PPO min-clip, S_c the pessimistic max-clip on the
centered cost advantage). After the policy loop, one ADMM step on the full batch (§2.3):
L̂ = κ_s S_c(θ_new; D) + (Ĵ_c − b); ξ* in closed form (paper eq. 96); smoothed slack
ξ ← (1−ϑ)ξ + ϑξ*; multiplier λ ← λ + ϱ(L̂ + ξ). The effective multiplier seen by the policy is
w = λ + ρ(L̂ + ξ) (Theorem 3, "implicit PID"). The penalty σ of the relaxation is warmed up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, EpochContext, PolicyEval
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

XI_BRANCH_POSITIVE, XI_BRANCH_ZERO, XI_BRANCH_NEGATIVE = 1.0, 0.0, -1.0


@dataclass(frozen=True)
class ACPOConfig(OnPolicyConfig):
    """ACPO hyperparameters (algorithms.md §2.5); the rest as the shared table §1.6.

    The defaults are this project's, chosen to keep the constraint at any budget (§2.5):
    Theorem 3's PI gains at CPPOPID's K_p = ρ = 0.1, K_i = ϱ = 0.01; the slack minimised with
    the policy (w = clip(λ + ρ L_c, 0, σ), never negative); the exact slack step (ϑ = 1,
    ξ₀ = ξ*); a soft start of the cap σ of the cost weight w: 0.5 for the first 10 epochs,
    then 0.5 → 20 over 10 more (a navigation task's random policy costs 3–5× the limit, and a
    controller at full authority answers at once with a cost term ~25× the reward term, under
    which the policy learns to avoid hazards and never to reach goals; counted in epochs of
    fixed size, so nothing depends on the run's length; 20 is above the multiplier the
    constraint needs, as the exact penalty must be, paper Lemma 2); a 40 % margin below the
    limit (the PI loop lags a rising cost by a few units, a 5-epoch mean of a navigation
    task's cost spreads by ±5–14, and the mean action costs more than the sampled one that
    trained); a constant actor LR (no decay to 0: the controller acts through the policy's
    steps, so a decayed LR leaves the last epochs of every run, whatever its length, without
    control). ``preset_config('acpo-code')`` and ``preset_config('paper')`` give the published
    variants.
    """

    lr_decay: bool = option(
        False,
        "decay the actor LR linearly to 0 over all epochs (off for ACPO: the controller acts "
        "through the policy's steps until the last epoch)",
    )

    rho: float = option(0.1, "ADMM penalty rho (proportional gain on the residual)", low=0.0)
    xi_lr: float = option(
        1.0, "slack smoothing weight vartheta (1 = exact slack step)", low=0.0, high=1.0
    )
    lambda_lr: float = option(0.01, "multiplier step varrho (integral gain)", low=0.0)
    lambda_init: float = option(0.001, "initial multiplier lambda_0")
    sigma_init: float = option(0.5, "initial exact-penalty weight sigma_0", low=0.0)
    sigma_max: float = option(
        20.0, "exact-penalty weight sigma_max (the cap of the cost weight w)", low=0.0
    )
    sigma_warmup_epochs: int = option(10, "epochs of the linear sigma warm-up", low=1)
    sigma_hold_epochs: int = option(
        10, "epochs sigma stays at sigma_init before its linear warm-up starts", low=0
    )
    sigma_schedule: str = option(
        "linear_warmup",
        "sigma schedule ('constant' = ACPO code)",
        choices=("linear_warmup", "constant"),
    )
    xi_init: str = option(
        "xi_star",
        "slack on the first ADMM step",
        choices=("neg_residual", "zero", "neg_residual_clip", "xi_star"),
    )
    policy_slack: str = option(
        "exact",
        "slack in the policy step: 'fixed' (ADMM: the last ADMM step's xi) or 'exact' "
        "(minimised jointly in closed form: w = clip(lambda + rho L_c, 0, sigma))",
        choices=("fixed", "exact"),
    )
    cost_margin: float = option(
        0.4,
        "safety margin as a fraction of the cost limit: the slack's lower bound is "
        "margin * b, so the constraint the controller holds is J_c <= (1 - margin) b",
        low=0.0,
        high=1.0,
    )
    admm_update: str = option(
        "per_epoch",
        "ADMM step once per epoch or after every pass",
        choices=("per_epoch", "per_pass"),
    )
    surrogate_scale: float = option(1.0, "kappa_s (1/(1-gamma) = paper-literal)", low=0.0)
    cost_clip: str = option(
        "pessimistic_max", "cost-ratio clipping", choices=("pessimistic_max", "none")
    )
    lambda_projection: str = option(
        "none", "projection of lambda", choices=("none", "zero_sigma", "zero_max")
    )
    lambda_max: float = option(1e6, "upper bound of lambda for lambda_projection=zero_max")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rho <= 0.0:
            raise ValueError("rho must be positive (it divides lambda)")


#: Named ACPO settings (``acpo-train --preset NAME``; explicit flags override them). The
#: defaults of :class:`ACPOConfig` are this project's (docs/algorithms.md §2.5); these
#: reproduce the two published variants (the paper gives no numbers, so both take the ACPO
#: code's ρ, ϑ, ϱ and σ):
#:
#: * ``acpo-code``: the ACPO code (OmniSafe fork): ADMM policy step with the slack held from
#:   the last ADMM step, ξ₀ = −L̂₀ (the "relaxed start"), σ ≡ 5, one ADMM step per epoch;
#: * ``paper``: Algorithm 3 as printed: ADMM step after every pass (not after the pass that
#:   triggers the KL stop), ξ₀ = 0, the 1/(1−γ) surrogate scaling, σ warmed up 1 → 5 over 50
#:   epochs (App. D).
PRESETS: dict[str, dict[str, Any]] = {
    "acpo-code": {
        "lr_decay": True,
        "rho": 0.01,
        "xi_lr": 0.1,
        "lambda_lr": 0.0002,
        "lambda_init": 0.001,
        "sigma_schedule": "constant",
        "sigma_init": 1.0,
        "sigma_max": 5.0,
        "sigma_warmup_epochs": 50,
        "sigma_hold_epochs": 0,
        "xi_init": "neg_residual",
        "policy_slack": "fixed",
        "cost_margin": 0.0,
        "admm_update": "per_epoch",
        "surrogate_scale": 1.0,
        "lambda_projection": "none",
    },
    "paper": {
        "lr_decay": True,
        "rho": 0.01,
        "xi_lr": 0.1,
        "lambda_lr": 0.0002,
        "lambda_init": 0.001,
        "sigma_schedule": "linear_warmup",
        "sigma_init": 1.0,
        "sigma_max": 5.0,
        "sigma_warmup_epochs": 50,
        "sigma_hold_epochs": 0,
        "xi_init": "zero",
        "policy_slack": "fixed",
        "cost_margin": 0.0,
        "admm_update": "per_pass",
        "surrogate_scale": 100.0,  # 1/(1 − γ) at γ = 0.99
        "lambda_projection": "none",
    },
}


def preset_config(name: str, **overrides: Any) -> ACPOConfig:
    """:class:`ACPOConfig` of preset ``name`` (``default``: the class defaults), with
    ``overrides`` on top."""
    if name != "default" and name not in PRESETS:
        raise ValueError(f"unknown ACPO preset {name!r}; known: default, {', '.join(PRESETS)}")
    return ACPOConfig(**{**PRESETS.get(name, {}), **overrides})


def xi_star(residual: np.ndarray, lam: np.ndarray, rho: float, sigma: float) -> np.ndarray:
    """Closed-form slack target of paper eq. 96 for constraint values ``residual`` (= L̂).

    argmin_ξ σ max(0, −ξ) + ρ/2 (L̂ + ξ + λ/ρ)²: with u = −L̂ − λ/ρ, ξ* = u if u > 0,
    otherwise min(0, u + σ/ρ).
    """
    u = -np.asarray(residual, np.float64) - np.asarray(lam, np.float64) / rho
    return np.where(u > 0.0, u, np.minimum(0.0, u + sigma / rho))


def xi_branch(residual: np.ndarray, lam: np.ndarray, rho: float, sigma: float) -> np.ndarray:
    """Which branch of eq. 96 fired: +1 (ξ* = u > 0), 0 (ξ* = 0), −1 (ξ* = u + σ/ρ < 0)."""
    u = -np.asarray(residual, np.float64) - np.asarray(lam, np.float64) / rho
    return np.where(
        u > 0.0,
        XI_BRANCH_POSITIVE,
        np.where(u + sigma / rho < 0.0, XI_BRANCH_NEGATIVE, XI_BRANCH_ZERO),
    )


def sigma_at(config: ACPOConfig, epoch: int) -> float:
    """σ_k = min(σ_max, σ_0 + max(0, k − H)Δ), H the hold epochs, Δ = (σ_max − σ_0)/warm-up
    epochs; or σ_max if constant."""
    if config.sigma_schedule == "constant":
        return config.sigma_max
    delta = (config.sigma_max - config.sigma_init) / config.sigma_warmup_epochs
    ramp = max(0, epoch - config.sigma_hold_epochs)
    return min(config.sigma_max, config.sigma_init + ramp * delta)


@dataclass(frozen=True)
class ADMMState:
    """Slack ξ and multiplier λ per constraint, and whether ξ was initialised."""

    xi: np.ndarray
    lam: np.ndarray
    initialized: bool


def admm_step(
    state: ADMMState, residual: np.ndarray, config: ACPOConfig, sigma: float
) -> tuple[ADMMState, dict[str, np.ndarray]]:
    """One slack/multiplier update (§2.3 steps 2–5) given L̂ (K,) at the new policy."""
    residual = np.asarray(residual, np.float64)
    xi = state.xi
    if not state.initialized:
        if config.xi_init == "neg_residual":
            xi = -residual
        elif config.xi_init == "neg_residual_clip":
            xi = np.minimum(-residual, 0.0)
        elif config.xi_init == "xi_star":
            xi = xi_star(residual, state.lam, config.rho, sigma)
        else:
            xi = np.zeros_like(residual)
    target = xi_star(residual, state.lam, config.rho, sigma)
    xi = (1.0 - config.xi_lr) * xi + config.xi_lr * target
    lam = state.lam + config.lambda_lr * (residual + xi)
    if config.lambda_projection == "zero_sigma":
        lam = np.clip(lam, 0.0, sigma)
    elif config.lambda_projection == "zero_max":
        lam = np.clip(lam, 0.0, config.lambda_max)
    info = {
        "xi_star": target,
        "xi_branch": xi_branch(residual, state.lam, config.rho, sigma),
        "w": lam + config.rho * (residual + xi),
    }
    return ADMMState(xi=xi, lam=lam, initialized=True), info


def proximal_term(
    u: torch.Tensor, rho: float, sigma: float, exact: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The constraint part of Loss_ACPO per constraint and its slope in L_c, ``(K,) -> (K,)``.

    ``u = L_c(θ; B) + λ/ρ`` (+ ξ for the fixed slack). Fixed slack (the ADMM policy step,
    §2.2): ρ/2 u², slope w = ρu. Exact slack: ξ minimised jointly with θ, i.e.
    Φ(u) = min_ξ σ max(0, −ξ) + ρ/2 (u + ξ)², which in closed form (eq. 96 substituted) is
    0 for u ≤ 0, ρ/2 u² for 0 ≤ ρu ≤ σ and σu − σ²/(2ρ) above, with slope
    w = clip(λ + ρ L_c, 0, σ): a multiplier that never pushes the cost up and saturates at the
    exact penalty σ. Differentiable (the reference form); ``w`` is what the hand form uses.
    """
    if not exact:
        return 0.5 * rho * (u * u), rho * u
    ru = rho * u
    value = torch.where(
        ru <= 0.0,
        torch.zeros_like(u),
        torch.where(ru <= sigma, 0.5 * rho * (u * u), sigma * u - 0.5 * sigma * sigma / rho),
    )
    # min(max(ρu, 0), σ) with σ a float or a 0-d tensor (the compiled step passes a tensor)
    w = torch.minimum(torch.clamp(ru.detach(), min=0.0), torch.as_tensor(sigma, dtype=ru.dtype))
    return value, w


def acpo_actor_loss(
    mb: Batch,
    pe: PolicyEval,
    config: ACPOConfig,
    shift: torch.Tensor,
    sigma: float = 0.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss_ACPO on a minibatch (§2.2); ``shift`` (K,) = Ĵ_c − b + ξ + λ/ρ (ξ left out for
    ``policy_slack='exact'``), the constant part of the squared term, computed once per policy
    loop by :func:`proximal_shift`; ``sigma`` the exact penalty (used by the exact slack)."""
    kappa, rho = config.surrogate_scale, config.rho
    s_r = clipped_reward_surrogate(pe.ratio, mb.adv_r, config.clip)
    if config.cost_clip == "pessimistic_max":
        s_c = pessimistic_cost_surrogate(pe.ratio, mb.adv_c, config.clip)
    else:
        s_c = plain_cost_surrogate(pe.ratio, mb.adv_c)
    u = kappa * s_c + shift  # = L_c(θ; B) + ξ + λ/ρ
    value, w = proximal_term(u, rho, sigma, config.policy_slack == "exact")
    proximal = value.sum()
    loss = proximal - kappa * s_r
    stats = {"acpo/reward_surrogate": s_r.detach(), "acpo/proximal": proximal.detach()}
    return loss, {**stats, **w_policy_stats(w.detach())}


def acpo_loss_and_gradient(
    mb: Batch, pe: PolicyEval, config: ACPOConfig, shift: torch.Tensor, sigma: float = 0.0
) -> HandGradient:
    """:func:`acpo_actor_loss` with its gradient (what the update runs):
    dL/dr_t = κ (Σ_k w_k dS_c,k/dr_t − dS_r/dr_t), w the slope of :func:`proximal_term`."""
    kappa, rho = config.surrogate_scale, config.rho
    s_r, slope_r = clipped_surrogate_and_slope(pe.ratio, mb.adv_r, config.clip)
    pessimistic = config.cost_clip == "pessimistic_max"
    s_c, slope_c = cost_surrogate_and_slope(pe.ratio, mb.adv_c, config.clip, pessimistic)
    u = kappa * s_c + shift
    value, w = proximal_term(u, rho, sigma, config.policy_slack == "exact")
    proximal = value.sum()
    g_ratio = slope_c @ (kappa * w) - kappa * slope_r
    stats = {"acpo/reward_surrogate": s_r, "acpo/proximal": proximal, **w_policy_stats(w)}
    return proximal - kappa * s_r, stats, g_ratio * pe.ratio, None, None


def w_policy_stats(w: torch.Tensor) -> dict[str, torch.Tensor]:
    """The multiplier each minibatch's policy step used (the loop logs its mean)."""
    k = w.shape[0]
    return {f"acpo/w_policy{suffix(i, k)}": w[i] for i in range(k)}


def proximal_shift(
    offset: np.ndarray, xi: np.ndarray, lam: np.ndarray, rho: float, exact: bool = False
) -> torch.Tensor:
    """The constant ``Ĵ_c − b + ξ + λ/ρ`` (K,) inside the squared term of Loss_ACPO; without
    ξ when the slack is minimised jointly (``policy_slack='exact'``)."""
    slack = 0.0 if exact else xi
    return torch.as_tensor(np.asarray(offset) + slack + lam / rho, dtype=torch.float32)


class _ADMMEpoch:
    """One epoch's ADMM steps (§2.4) around the policy loop: the batch, the cost offset and σ
    are fixed for the epoch; ``admm`` moves ξ and λ (per epoch after the loop, or after each
    pass), ``consts`` gives the loop the constants of its next pass."""

    def __init__(
        self, algo: ACPO, batch: Batch, offset: np.ndarray, jc_valid: bool, sigma: float
    ) -> None:
        self.algo, self.batch, self.offset, self.jc_valid = algo, batch, offset, jc_valid
        self.sigma, self.sigma_t = sigma, torch.tensor(sigma, dtype=torch.float32)
        self.info: dict[str, np.ndarray] = {}  # the last ADMM step's diagnostics

    def residual(self) -> np.ndarray:
        """L̂ at the current policy: the scaled cost surrogate plus the offset Ĵ_c − target."""
        cfg = self.algo.config
        return cfg.surrogate_scale * self.algo._cost_surrogate(self.batch) + self.offset

    def admm(self, _: int | None = None) -> np.ndarray:
        """One ADMM step at the current policy (skipped without Ĵ_c); returns L̂."""
        residual = self.residual()
        if self.jc_valid:
            algo = self.algo
            algo.admm, self.info = admm_step(algo.admm, residual, algo.config, self.sigma)
        return residual

    def consts(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy loss's constants for the next pass: the proximal shift (K,) and σ."""
        cfg, admm = self.algo.config, self.algo.admm
        exact = cfg.policy_slack == "exact"
        return proximal_shift(self.offset, admm.xi, admm.lam, cfg.rho, exact), self.sigma_t


class ACPO(Algorithm):
    """ACPO with K ≥ 1 constraints; each constraint has its own slack and multiplier."""

    name = "acpo"
    config_class = ACPOConfig

    def __init__(self, config: ACPOConfig, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        k = self.core.num_costs
        self.admm = ADMMState(
            xi=np.zeros(k), lam=np.full(k, config.lambda_init), initialized=False
        )
        self.loss = PolicyLoss(  # consts: the shift (K,) and σ
            lambda mb, pe, shift, sigma: acpo_actor_loss(mb, pe, config, shift, sigma),
            lambda mb, pe, shift, sigma: acpo_loss_and_gradient(mb, pe, config, shift, sigma),
        )

    def _cost_surrogate(self, batch: Batch) -> np.ndarray:
        pe = self.core.evaluate(batch)
        if self.config.cost_clip == "pessimistic_max":
            s_c = pessimistic_cost_surrogate(pe.ratio, batch.adv_c, self.config.clip)
        else:
            s_c = plain_cost_surrogate(pe.ratio, batch.adv_c)
        return s_c.double().numpy()

    def _update(self) -> dict[str, float]:
        cfg, core = self.config, self.core
        # §2.4: rollout done; Ĵ_c from the window; σ_k from the schedule.
        ctx: EpochContext = core.context()
        sigma = sigma_at(cfg, core.epoch)
        # ξ ≥ margin·b (strict feasibility with that margin) is the limit tightened by it.
        target = ctx.limits * (1.0 - cfg.cost_margin)
        offset = (ctx.jc - target) if ctx.jc_valid else np.zeros_like(ctx.jc)
        batch, stats = core.prepare_batch()
        s_c_before = self._cost_surrogate(batch)
        step = _ADMMEpoch(self, batch, offset, ctx.jc_valid, sigma)
        # ξ and λ change between the policy passes only with admm_update=per_pass.
        per_pass = cfg.admm_update == "per_pass"
        stats.update(
            core.policy_loop(
                batch, self.loss, on_pass_end=step.admm if per_pass else None, consts=step.consts
            )
        )
        residual = step.residual() if per_pass else step.admm()
        last_info = step.info
        s_c_after = self._cost_surrogate(batch)
        w = self.admm.lam + cfg.rho * (residual + self.admm.xi)
        k = core.num_costs
        stats["acpo/sigma"] = sigma
        stats["acpo/rho"] = cfg.rho
        stats["acpo/admm_skipped"] = float(not ctx.jc_valid)
        for i in range(k):
            s = suffix(i, k)
            stats[f"acpo/lambda{s}"] = float(self.admm.lam[i])
            stats[f"acpo/xi{s}"] = float(self.admm.xi[i])
            stats[f"acpo/xi_star{s}"] = float(last_info.get("xi_star", [np.nan] * k)[i])
            stats[f"acpo/xi_branch{s}"] = float(last_info.get("xi_branch", [np.nan] * k)[i])
            stats[f"acpo/L_hat{s}"] = float(residual[i])
            stats[f"acpo/residual{s}"] = float(residual[i] + self.admm.xi[i])
            stats[f"acpo/w{s}"] = float(w[i])
            stats[f"acpo/cost_target{s}"] = float(target[i] - self.admm.xi[i])
            stats[f"acpo/S_c_before{s}"] = float(s_c_before[i])
            stats[f"acpo/S_c_after{s}"] = float(s_c_after[i])
        stats.update(core.finish_epoch(ctx))
        return stats

    def algorithm_state(self) -> dict[str, Any]:
        return {
            "xi": self.admm.xi.tolist(),
            "lambda": self.admm.lam.tolist(),
            "initialized": self.admm.initialized,
        }

    def load_algorithm_state(self, state: dict[str, Any]) -> None:
        self.admm = ADMMState(
            xi=np.asarray(state["xi"], np.float64),
            lam=np.asarray(state["lambda"], np.float64),
            initialized=bool(state["initialized"]),
        )
