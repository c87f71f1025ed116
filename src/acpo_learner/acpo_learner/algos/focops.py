"""FOCOPS: First-Order Constrained Optimization in Policy Space, OmniSafe variant
(``docs/algorithms.md`` §6).

Zhang, Vuong & Ross (2020), "First Order Constrained Optimization in Policy Space". Two stages
per epoch:

1. the cost multiplier ν takes one optimizer step on ℓ(ν) = −ν(Ĵ_c − b) and is projected onto
   [0, ν_max] (Adam, lr 0.035, ν₀ = 0.001, ν_max = 2);
2. the policy is fitted to the non-parametric optimum of the constrained KL-regularised problem
   by minimising, per minibatch B of the PPO loop (§1.4, 40 passes, KL stop 0.02),

       Â^F_t = (Â_t − ν Â^c_t) / (1 + ν),   k_t = KL(π_θ(·|s_t) || π_old(·|s_t)),
       Loss(θ; B) = 1/|B| Σ_t (k_t − r_t Â^F_t / λ_T) · 1[k_t ≤ η],

   with temperature λ_T (OmniSafe's ``focops_lam``, *not* the cost multiplier) and per-state
   threshold η; the indicator uses the detached k_t, so states that already moved more than η
   drop out. No ratio clipping.

``focops_mask = omnisafe`` reproduces OmniSafe 0.5.0's loss instead: there k_t has shape
(B, 1) and r_t Â^F_t shape (B,), so its expression broadcasts to (B, B) and averages to
mean_t(k_t m_t) − mean_t(m_t) · mean_t(r_t Â^F_t) / λ_T: the mask keeps states out of the KL
term only, and every state, however far it moved, keeps its advantage term (the original
FOCOPS code has all three as (B, 1), the per-state loss above).

**DECISION** (§6): OmniSafe's variant — Adam on ν and the (1 + ν)-normalised advantage;
``focops_nu_optimizer = sgd`` (with ``nu_lr = 0.01``) and ``focops_adv_norm = false`` give the
original FOCOPS code's plain ν ← clip(ν + lr(Ĵ_c − b), 0, 2) and Â − νÂ^c. Without a finished
episode the ν step is skipped (§1.3). Epoch order: rollout → Ĵ_c → ν step → snapshot π_old →
PPO loop → LR step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.lagrange import Lagrange, combined_advantage
from acpo_learner.algos.losses import HandActorLoss, HandGradient, PolicyLoss
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.config import option
from acpo_learner.core.networks import gaussian_kl, gaussian_kl_terms

#: ``focops_mask`` values: the per-state indicator, or OmniSafe 0.5.0's (B, B) broadcast.
MASKS = ("per_state", "omnisafe")


@dataclass(frozen=True)
class FOCOPSConfig(OnPolicyConfig):
    """FOCOPS hyperparameters (algorithms.md §1.6, §6); the rest as the shared table."""

    focops_lam: float = option(1.5, "temperature lambda_T of the FOCOPS loss", low=0.0)
    focops_eta: float = option(0.02, "per-state KL(new||old) threshold eta of the mask", low=0.0)
    nu_init: float = option(0.001, "initial cost multiplier nu_0", low=0.0)
    nu_lr: float = option(0.035, "cost multiplier learning rate", low=0.0)
    nu_max: float = option(2.0, "upper bound of the cost multiplier nu", low=0.0)
    focops_nu_optimizer: str = option(
        "adam",
        "nu optimizer ('sgd' = original FOCOPS: nu += lr (J_c - b))",
        choices=Lagrange.OPTIMIZERS,
    )
    focops_adv_norm: bool = option(True, "divide A - nu A_c by (1 + nu) (OmniSafe)")
    focops_mask: str = option(
        "per_state",
        "what the KL mask removes: 'per_state' = a state's whole term (FOCOPS paper and code); "
        "'omnisafe' = OmniSafe 0.5.0's broadcast loss (KL term per state, advantage term "
        "scaled by the kept fraction)",
        choices=MASKS,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.focops_lam <= 0.0:
            raise ValueError("focops_lam must be positive (it divides the advantage term)")
        if self.nu_init > self.nu_max:
            raise ValueError(f"nu_init={self.nu_init} exceeds nu_max={self.nu_max}")


@torch.no_grad()
def focops_loss_and_gradient(
    ratio: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    mean_old: torch.Tensor,
    log_std_old: torch.Tensor,
    adv_over_t: torch.Tensor,
    eta: float,
    inv_var_old: torch.Tensor | None = None,
    mask: str = "per_state",
) -> tuple[torch.Tensor, ...]:
    """``1/|B| Σ_t (k_t − r_t Â^F_t / λ_T) · 1[k_t ≤ η]`` and its gradient, written out.

    With k_t = KL(π_θ || π_old) of diagonal Gaussians with a state-independent σ and m_t the
    mask: dL/dr_t = −m_t Â^F_t / (λ_T |B|), dL/dμ_t = m_t (μ_t − μ_old,t) / (σ_old² |B|) and
    dL/dlog σ = (σ²/σ_old² − 1) Σ_t m_t / |B|. With ``mask='omnisafe'`` the advantage term
    is weighted by the kept fraction m̄ instead of m_t: dL/dr_t = −m̄ Â^F_t / (λ_T |B|).
    ``inv_var_old`` (1/σ_old², the same for every minibatch of an epoch) may be passed in
    precomputed. Returns ``(loss, k, mask, dL/dr, dL/dμ, dL/dlog σ)``; a test compares them
    with autograd through :func:`focops_scaled_loss`.
    """
    kl, diff, inv_var_old, var_ratio = gaussian_kl_terms(
        mean, log_std, mean_old, log_std_old, inv_var_old
    )
    keep = (kl <= eta).to(ratio.dtype)
    w = keep / keep.shape[0]
    if mask == "per_state":
        w_adv = w
        loss = ((kl - ratio * adv_over_t) * w).sum()
    else:  # every state's advantage term, weighted by the kept fraction
        w_adv = keep.mean().expand_as(w) / keep.shape[0]
        loss = (kl * w).sum() - (ratio * adv_over_t * w_adv).sum()
    g_ratio = -w_adv * adv_over_t
    g_mean = diff * (w.unsqueeze(-1) * inv_var_old)
    g_log_std = (var_ratio - 1.0) * w.sum()
    return loss, kl, keep, g_ratio, g_mean, g_log_std


def focops_actor_loss(
    mb: Batch,
    pe: PolicyEval,
    nu: torch.Tensor,
    temperature: float,
    eta: float,
    adv_norm: bool,
    mask: str = "per_state",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss_FOCOPS on a minibatch (§6), differentiable; ``nu (1,)`` is fixed during the loop."""
    adv_over_t = focops_advantage(mb, nu, adv_norm) / temperature
    return focops_scaled_loss(mb, pe, adv_over_t, eta, mask)


def focops_advantage(batch: Batch, nu: torch.Tensor, adv_norm: bool) -> torch.Tensor:
    """Â^F = (Â − ν Â^c)/(1 + ν) (OmniSafe), or Â − ν Â^c without the normalisation."""
    if adv_norm:
        return combined_advantage(batch.adv_r, batch.adv_c, nu)
    return batch.adv_r - batch.adv_c @ nu


def focops_scaled_loss(
    mb: Batch, pe: PolicyEval, adv_over_t: torch.Tensor, eta: float, mask: str = "per_state"
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss_FOCOPS given the minibatch's Â^F / λ_T, differentiable (the reference form; the
    update runs :func:`focops_hand_loss`). The mask uses the detached KL; with
    ``mask='omnisafe'`` it is OmniSafe 0.5.0's broadcast loss in closed form,
    mean(k m) − mean(m) · mean(r Â^F / λ_T)."""
    kl = gaussian_kl(pe.mean, pe.log_std, mb.mean_old, mb.log_std_old)
    keep = (kl.detach() <= eta).to(pe.ratio.dtype)
    if mask == "per_state":
        loss = ((kl - pe.ratio * adv_over_t) * keep).mean()
    else:
        loss = (kl * keep).mean() - keep.mean() * (pe.ratio * adv_over_t).mean()
    return loss, focops_stats(kl.detach(), keep)


def focops_hand_loss(
    eta: float, inv_var_old: torch.Tensor, mask: str = "per_state"
) -> HandActorLoss:
    """Loss_FOCOPS with its gradient, for minibatches whose reward-advantage slot holds
    Â^F / λ_T (what the update feeds the PPO loop)."""

    def loss(mb: Batch, pe: PolicyEval) -> HandGradient:
        value, kl, keep, g_ratio, g_mean, g_log_std = focops_loss_and_gradient(
            pe.ratio,
            pe.mean,
            pe.log_std,
            mb.mean_old,
            mb.log_std_old,
            mb.adv_r,
            eta,
            inv_var_old,
            mask,
        )
        return value, focops_stats(kl, keep), g_ratio * pe.ratio, g_mean, g_log_std

    return HandActorLoss(loss)


def focops_policy_loss(eta: float, mask: str = "per_state") -> PolicyLoss:
    """Loss_FOCOPS for minibatches whose reward-advantage slot holds Â^F / λ_T, and its hand
    form (1/σ_old² is recomputed per minibatch from ``mb.log_std_old``: same numbers)."""

    def hand(mb: Batch, pe: PolicyEval) -> HandGradient:
        return focops_hand_loss(eta, torch.exp(-2.0 * mb.log_std_old), mask).fn(mb, pe)

    return PolicyLoss(lambda mb, pe: focops_scaled_loss(mb, pe, mb.adv_r, eta, mask), hand)


def focops_stats(kl_new_old: torch.Tensor, keep: torch.Tensor) -> dict[str, torch.Tensor]:
    return {
        "focops/masked_fraction": 1.0 - keep.mean(),
        "focops/kl_new_old": kl_new_old.mean(),
    }


class FOCOPS(Algorithm):
    """FOCOPS with a single constraint and an Adam-driven multiplier ν (§6)."""

    name = "focops"
    config_class = FOCOPSConfig
    multi_constraint = False

    def __init__(self, config: FOCOPSConfig, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.multiplier = Lagrange(
            1, config.nu_init, config.nu_lr, config.focops_nu_optimizer, upper=config.nu_max
        )
        self.loss = focops_policy_loss(config.focops_eta, config.focops_mask)

    def _update(self) -> dict[str, float]:
        cfg, core = self.config, self.core
        # §6: rollout done; Ĵ_c from the window; ν step (skipped without a finished episode).
        ctx = core.context()
        if ctx.jc_valid:
            self.multiplier.update(ctx.jc - ctx.limits)
        nu = self.multiplier.value
        nu_t = torch.as_tensor(nu, dtype=torch.float32)
        batch, stats = core.prepare_batch()  # snapshot of π_old

        # ν is fixed during the loop: Â^F / λ_T is formed once and rides in the minibatches'
        # reward-advantage slot (the same numbers focops_actor_loss forms per minibatch).
        scaled = focops_advantage(batch, nu_t, cfg.focops_adv_norm) / cfg.focops_lam
        stats.update(core.policy_loop(batch._replace(adv_r=scaled), self.loss))
        stats["focops/nu"] = float(nu[0])
        stats["focops/nu_skipped"] = float(not ctx.jc_valid)
        stats.update(core.finish_epoch(ctx))
        return stats

    def algorithm_state(self) -> dict[str, Any]:
        return {"multiplier": self.multiplier.state_dict()}

    def load_algorithm_state(self, state: dict[str, Any]) -> None:
        self.multiplier.load_state_dict(state["multiplier"])
