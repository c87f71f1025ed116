"""CPO: Constrained Policy Optimization, OmniSafe variant (``docs/algorithms.md`` §7).

Achiam, Held, Tamar & Abbeel (2017), "Constrained Policy Optimization". Once per epoch, on the
full batch D, the actor takes the step that solves the linear-quadratic trust-region problem

    max_Δ  gᵀΔ   s.t.   c + b_gᵀΔ ≤ 0,   ½ ΔᵀHΔ ≤ δ,

with g = ∇S^plain_r, b_g = κ ∇S^plain_c at θ_old, H the damped KL Hessian (Fisher), c = Ĵ_c − b
in episodic units and δ = ``target_kl``. With x = H⁻¹g, p = H⁻¹b_g (conjugate gradient),
q = xᵀHx, r = gᵀp, s = b_gᵀp the case analysis of §7 (paper Theorem 2 / appendix 10.2) picks the
TRPO step (cases 3, 4), the dual solution (x − ν*p)/λ* (cases 1, 2) or the pure recovery step
−√(2δ/s) p (case 0); a backtracking line search (§7 step 6) then accepts a fraction of it. The
critics are regressed afterwards by the shared PPO loop (10 passes of 128, lr 1e-3).

**DECISION** (sign of r in cases 1–2, ``cpo_dual_sign``): the paper's appendix states the dual
for the *minimisation* form, min gᵀx with g the descent gradient, so its ν* = (λc − r)₊/s uses
r = −gᵀH⁻¹b_g for our ascent gradient g. OmniSafe plugs the ascent r into those formulas; in
cases 1–2 its step then misses the optimum of the problem above, and can violate the linearised
constraint (the 2-D tests in ``test_cpo_focops.py`` show both). Default ``derived``: the dual
of the problem above, ν* = (λc + r)₊/s, f_a = −½(A/λ + Bλ) + rc/s, Λ_a = {λ ≥ 0: λc + r > 0};
``omnisafe`` reproduces OmniSafe. Cases 0, 3, 4 and A, B do not depend on the sign. Projections
are onto the stated intervals intersected with λ ≥ 0; an empty interval drops its candidate.

**DECISION** (no finished episode yet, §1.3): Ĵ_c is unknown, and c is taken as 0 (the policy
is treated as at the limit: the step may not increase the cost surrogate), as ACPO and P3O do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.algos.trust_region import (
    Candidate,
    backtracking_line_search,
    conjugate_gradient,
    flat_grad,
    flat_params,
    gaussian_fisher_vector_product,
    set_flat_params_,
)
from acpo_learner.config import option
from acpo_learner.core.networks import gaussian_kl, gaussian_log_prob

#: §7 case ids, as OmniSafe's ``Misc/OptimCase``.
CASE_INFEASIBLE, CASE_RECOVERY, CASE_BOUNDARY, CASE_FEASIBLE, CASE_NO_COST_GRAD = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class CPOConfig(OnPolicyConfig):
    """CPO hyperparameters (algorithms.md §1.6, §7); the rest as the shared table.

    ``update_iters``/``batch_size``/``critic_lr`` configure the critic regression only; the
    actor is set directly by the line search (``actor_lr`` is unused).
    """

    critic_lr: float = option(1e-3, "critic Adam learning rate (constant)", low=0.0)
    batch_size: int = option(128, "critic minibatch size", low=1)
    update_iters: int = option(10, "critic passes over the epoch's batch", low=1)
    target_kl: float = option(0.01, "trust-region size delta on KL(old||new)", low=0.0)
    kl_early_stop: bool = option(False, "unused by CPO (the line search bounds the KL)")
    cg_iters: int = option(15, "conjugate-gradient iterations", low=1)
    cg_damping: float = option(0.1, "damping added to the Fisher-vector product", low=0.0)
    cg_residual_tol: float = option(1e-10, "CG stops below this squared residual", low=0.0)
    line_search_steps: int = option(20, "backtracking steps of the line search", low=1)
    line_search_decay: float = option(0.8, "step shrink factor beta per backtrack", low=0.0)
    cost_grad_tol: float = option(1e-6, "case 4 when |b_g|^2 <= this and c < 0", low=0.0)
    cpo_surrogate_scale: float = option(
        1.0, "kappa: scale of the cost surrogate against J_c - b (1 = OmniSafe)", low=0.0
    )
    cpo_dual_sign: str = option(
        "derived",
        "sign of r in the case-1/2 dual ('omnisafe' = OmniSafe's ascent-r formulas)",
        choices=("derived", "omnisafe"),
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.target_kl <= 0.0:
            raise ValueError("target_kl must be positive for CPO (it is the trust region)")
        if not 0.0 < self.line_search_decay < 1.0:
            raise ValueError("line_search_decay must lie in (0, 1)")


class CPOSolution(NamedTuple):
    """Solution of the §7 subproblem: the step is ``x_coef * x + p_coef * p``."""

    case: int
    A: float
    B: float
    lam: float
    nu: float
    x_coef: float
    p_coef: float


def cpo_case(
    q: float, r: float, s: float, c: float, delta: float, cost_grad_sq: float, cost_grad_tol: float
) -> tuple[int, float, float]:
    """§7 step 4: the case id and A = q − r²/s, B = 2δ − c²/s (both 0 in case 4)."""
    if cost_grad_sq <= cost_grad_tol and c < 0.0:
        return CASE_NO_COST_GRAD, 0.0, 0.0
    if s > 0.0:
        big_a, big_b = q - r * r / s, 2.0 * delta - c * c / s
    else:  # b_g = 0 with c >= 0: no linearised step can reach the constraint
        big_a, big_b = q, -math.inf
    if c < 0.0:
        return (CASE_FEASIBLE if big_b < 0.0 else CASE_BOUNDARY), big_a, big_b
    return (CASE_RECOVERY if big_b >= 0.0 else CASE_INFEASIBLE), big_a, big_b


def _project(value: float, low: float, high: float) -> float | None:
    """``value`` clipped to ``[max(low, 0), high]``; None if that interval is empty."""
    low = max(low, 0.0)
    if low > high or math.isinf(low):
        return None
    return min(max(value, low), high)


def solve_cpo_subproblem(
    q: float,
    r: float,
    s: float,
    c: float,
    delta: float,
    cost_grad_sq: float,
    cost_grad_tol: float,
    dual_sign: str = "derived",
) -> CPOSolution:
    """Case analysis and step coefficients of §7 steps 4–5 (see the module docstring)."""
    case, big_a, big_b = cpo_case(q, r, s, c, delta, cost_grad_sq, cost_grad_tol)
    if case in (CASE_FEASIBLE, CASE_NO_COST_GRAD):
        alpha = math.sqrt(2.0 * delta / q) if q > 0.0 else 0.0
        lam = 1.0 / alpha if alpha > 0.0 else math.inf
        return CPOSolution(case, big_a, big_b, lam, 0.0, alpha, 0.0)
    if case == CASE_INFEASIBLE:
        nu = math.sqrt(2.0 * delta / s) if s > 0.0 else 0.0
        return CPOSolution(case, big_a, big_b, 0.0, nu, 0.0, -nu)
    # Cases 1, 2. r_d is the appendix's r (descent-gradient convention), see the DECISION.
    r_d = -r if dual_sign == "derived" else r
    bound = r_d / c if c != 0.0 else (-math.inf if r_d < 0.0 else math.inf)
    lam_a = math.sqrt(max(big_a, 0.0) / big_b) if big_b > 0.0 else math.inf
    lam_b = math.sqrt(q / (2.0 * delta))
    if c < 0.0:
        lam_a_star, lam_b_star = _project(lam_a, 0.0, bound), _project(lam_b, bound, math.inf)
    else:
        lam_a_star, lam_b_star = _project(lam_a, bound, math.inf), _project(lam_b, 0.0, bound)

    def f_a(lam: float | None) -> float:
        if lam is None or lam <= 0.0 or math.isinf(lam):
            return -math.inf
        return -0.5 * (big_a / lam + big_b * lam) - r_d * c / s

    def f_b(lam: float | None) -> float:
        if lam is None or lam <= 0.0 or math.isinf(lam):
            return -math.inf
        return -0.5 * (q / lam + 2.0 * delta * lam)

    use_a = f_a(lam_a_star) >= f_b(lam_b_star)
    lam = (lam_a_star if use_a else lam_b_star) or 0.0
    nu = max(0.0, lam * c - r_d) / s
    inv_lam = 1.0 / lam if lam > 0.0 else math.inf
    return CPOSolution(case, big_a, big_b, lam, nu, inv_lam, -nu * inv_lam)


def plain_surrogates(
    batch: Batch, pe: PolicyEval, cost_scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """S^plain_r = mean r_t Â_t and κ S^plain_c = κ mean r_t Â^c_t on the full batch (K = 1)."""
    return (pe.ratio * batch.adv_r).mean(), cost_scale * (pe.ratio * batch.adv_c[:, 0]).mean()


class CPO(Algorithm):
    """CPO with a single constraint (§7)."""

    name = "cpo"
    config_class = CPOConfig
    multi_constraint = False

    def _evaluate(self, batch: Batch) -> PolicyEval:
        """The policy on the whole batch with autograd's graph (for the surrogates' gradients);
        the line search's candidates, without one, go through the core's blocked
        :meth:`OnPolicyCore.evaluate`."""
        mean, log_std = self.core.actor(batch.obs)
        logp = gaussian_log_prob(batch.act, mean, log_std)
        return PolicyEval(logp, torch.exp(logp - batch.logp_old), mean, log_std)

    def _update_actor(self, batch: Batch, c: float) -> dict[str, float]:
        """§7 steps 1–6 on the full batch; sets the actor to θ_old + β^j Δθ."""
        cfg, actor = self.config, self.core.actor
        params = list(actor.parameters())
        theta_old = flat_params(params)
        s_r, s_c = plain_surrogates(batch, self._evaluate(batch), cfg.cpo_surrogate_scale)
        g = flat_grad(s_r, params, retain_graph=True)
        b_g = flat_grad(s_c, params)
        s_r_old, s_c_old = float(s_r.detach()), float(s_c.detach())
        fvp = gaussian_fisher_vector_product(
            actor, batch.obs, batch.mean_old, batch.log_std_old, cfg.cg_damping
        )
        x = conjugate_gradient(fvp, g, cfg.cg_iters, cfg.cg_residual_tol)
        p = conjugate_gradient(fvp, b_g, cfg.cg_iters, cfg.cg_residual_tol)
        q, r, s = float(x @ fvp(x)), float(g @ p), float(b_g @ p)
        delta = cfg.target_kl
        sol = solve_cpo_subproblem(
            q, r, s, c, delta, float(b_g @ b_g), cfg.cost_grad_tol, cfg.cpo_dual_sign
        )
        step = sol.x_coef * x + sol.p_coef * p

        @torch.no_grad()
        def evaluate(fraction: float) -> Candidate:
            set_flat_params_(params, theta_old + fraction * step)
            pe = self.core.evaluate(batch)
            new_r, new_c = plain_surrogates(batch, pe, cfg.cpo_surrogate_scale)
            kl = gaussian_kl(batch.mean_old, batch.log_std_old, pe.mean, pe.log_std).mean()
            return Candidate(float(new_r) - s_r_old, float(new_c) - s_c_old, float(kl))

        search = backtracking_line_search(
            evaluate,
            cfg.line_search_steps,
            cfg.line_search_decay,
            max_kl=delta,
            cost_tolerance=max(0.0, -c),
            require_improvement=sol.case > CASE_RECOVERY,
        )
        if search.accepted_index == 0 or not bool(torch.isfinite(step).all()):
            # No acceptable step (or a degenerate dual, e.g. lambda* = 0 gives 1/lambda = inf):
            # keep theta_old, never 0 * inf = NaN.
            final_step = torch.zeros_like(step)
        else:
            final_step = search.step_fraction * step
        set_flat_params_(params, theta_old + final_step)
        with torch.no_grad():
            pe = self.core.evaluate(batch)
            new_r, new_c = plain_surrogates(batch, pe, cfg.cpo_surrogate_scale)
            kl = gaussian_kl(batch.mean_old, batch.log_std_old, pe.mean, pe.log_std).mean()
        return {
            "cpo/case": float(sol.case),
            "cpo/c": c,
            "cpo/q": q,
            "cpo/r": r,
            "cpo/s": s,
            "cpo/A": sol.A,
            "cpo/B": sol.B,
            "cpo/lambda_star": sol.lam,
            "cpo/nu_star": sol.nu,
            "cpo/accepted_index": float(search.accepted_index),
            "cpo/step_fraction": search.step_fraction,
            "cpo/step_norm": float(final_step.norm()),
            "cpo/grad_norm": float(g.norm()),
            "cpo/cost_grad_norm": float(b_g.norm()),
            "cpo/kl": float(kl),
            "cpo/expected_improvement": float(g @ final_step),
            "cpo/actual_improvement": float(new_r) - s_r_old,
            "cpo/cost_change": float(new_c) - s_c_old,
            "loss/policy": -float(new_r),
            "policy/kl": float(kl),
        }

    def _update(self) -> dict[str, float]:
        core = self.core
        # §7: rollout done; Ĵ_c from the window (c = 0 without a finished episode).
        ctx = core.context()
        c = float(ctx.jc[0] - ctx.limits[0]) if ctx.jc_valid else 0.0
        batch, stats = core.prepare_batch()
        actor_stats = self._update_actor(batch, c)
        # Critic regression with the shared loop (§1.4), actor untouched.
        stats.update(core.policy_loop(batch, None, train_actor=False))
        stats.update(actor_stats)
        stats["cpo/jc_valid"] = float(ctx.jc_valid)
        stats.update(core.finish_epoch(ctx))
        return stats
