"""CPO's case analysis and step against hand-solved 2-D problems; the FOCOPS loss by hand;
both algorithms' ``update()`` on a tiny random epoch (``algorithms.md`` §6, §7, §10)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from acpo_learner.algos import get_algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.cpo import (
    CASE_BOUNDARY,
    CASE_FEASIBLE,
    CASE_INFEASIBLE,
    CASE_NO_COST_GRAD,
    CASE_RECOVERY,
    CPO,
    CPOConfig,
    cpo_case,
    solve_cpo_subproblem,
)
from acpo_learner.algos.focops import FOCOPS, FOCOPSConfig, focops_actor_loss
from acpo_learner.core.buffer import Transition

DELTA = 0.5  # ½ΔᵀHΔ ≤ δ = 0.5 is the ellipse ΔᵀHΔ ≤ 1


# ---------------------------------------------------------------- CPO: case analysis
@pytest.mark.parametrize(
    ("q", "r", "s", "c", "cost_grad_sq", "case"),
    [
        # b_g ≈ 0 and feasible: plain TRPO (case 4)
        (1.0, 0.0, 0.0, -1.0, 1e-7, CASE_NO_COST_GRAD),
        # c < 0, B = 2δ − c²/s = 1 − 4 < 0: the whole trust region is feasible
        (1.0, 0.5, 1.0, -2.0, 1.0, CASE_FEASIBLE),
        # c < 0, B = 1 − 0.25 ≥ 0: the constraint boundary cuts the trust region
        (1.0, 0.5, 1.0, -0.5, 1.0, CASE_BOUNDARY),
        # c ≥ 0, B ≥ 0: infeasible now, feasible points inside the trust region
        (1.0, 0.5, 1.0, 0.5, 1.0, CASE_RECOVERY),
        (1.0, 0.5, 1.0, 0.0, 1.0, CASE_RECOVERY),  # c = 0 counts as infeasible side
        # c ≥ 0, B < 0: no feasible point in the trust region
        (1.0, 0.5, 1.0, 2.0, 1.0, CASE_INFEASIBLE),
        # b_g ≈ 0 but infeasible: not case 4 (s = 0, nothing reaches the constraint)
        (1.0, 0.0, 0.0, 1.0, 1e-7, CASE_INFEASIBLE),
    ],
)
def test_case_selection(q, r, s, c, cost_grad_sq, case):
    assert cpo_case(q, r, s, c, DELTA, cost_grad_sq, 1e-6)[0] == case


def test_case_quantities_A_and_B():
    _, big_a, big_b = cpo_case(1.25, 1.0, 2.0, -0.5, DELTA, 1.0, 1e-6)
    assert big_a == pytest.approx(1.25 - 1.0 / 2.0)
    assert big_b == pytest.approx(1.0 - 0.25 / 2.0)


# ---------------------------------------------------------------- CPO: 2-D programs
def _cpo_step(h, g, b, c, dual_sign="derived"):
    """The CPO step for H, g, b_g, c with exact x = H⁻¹g, p = H⁻¹b_g."""
    h, g, b = (np.asarray(v, np.float64) for v in (h, g, b))
    x, p = np.linalg.solve(h, g), np.linalg.solve(h, b)
    sol = solve_cpo_subproblem(
        float(x @ h @ x), float(g @ p), float(b @ p), c, DELTA, float(b @ b), 1e-6, dual_sign
    )
    return sol, sol.x_coef * x + sol.p_coef * p


H_ELLIPSE = np.diag([1.0, 4.0])  # trust region Δ₁² + 4Δ₂² ≤ 1
G_DIAG, B_FIRST = (1.0, 1.0), (1.0, 0.0)  # max Δ₁ + Δ₂ subject to c + Δ₁ ≤ 0


@pytest.mark.parametrize(
    ("h", "g", "b", "c", "case", "optimum"),
    [
        # c = −2: Δ₁ ≤ 2 holds on the whole ellipse; TRPO step H⁻¹g / √(gᵀH⁻¹g) · √(2δ),
        # H⁻¹g = (1, ¼), gᵀH⁻¹g = 5/4 → (2/√5, 1/(2√5)).
        (H_ELLIPSE, G_DIAG, B_FIRST, -2.0, CASE_FEASIBLE, (2 / 5**0.5, 0.5 / 5**0.5)),
        # c = −½: Δ₁ ≤ ½ binds; on the boundary Δ₁ = ½, 4Δ₂² = ¾ → (½, √3/4).
        (H_ELLIPSE, G_DIAG, B_FIRST, -0.5, CASE_BOUNDARY, (0.5, 3**0.5 / 4)),
        # c = +½ (violated): Δ₁ ≤ −½ is reachable; optimum (−½, √3/4).
        (H_ELLIPSE, G_DIAG, B_FIRST, 0.5, CASE_RECOVERY, (-0.5, 3**0.5 / 4)),
        # c = 2: Δ₁ ≤ −2 is unreachable; pure recovery −√(2δ/s) p = −(1, 0).
        (H_ELLIPSE, G_DIAG, B_FIRST, 2.0, CASE_INFEASIBLE, (-1.0, 0.0)),
        # b_g = 0, feasible: TRPO step.
        (H_ELLIPSE, G_DIAG, (0.0, 0.0), -1.0, CASE_NO_COST_GRAD, (2 / 5**0.5, 0.5 / 5**0.5)),
        # Unit disk, max Δ₁ s.t. Δ₁ + Δ₂ ≤ ½: circle ∩ line, Δ₁ = (1 + √7)/4, Δ₂ = (1 − √7)/4.
        (
            np.eye(2),
            (1.0, 0.0),
            (1.0, 1.0),
            -0.5,
            CASE_BOUNDARY,
            (0.25 + 7**0.5 / 4, 0.25 - 7**0.5 / 4),
        ),
        # Unit disk, Δ₂ ≤ ½ cuts the disk but does not bind at the TRPO optimum (1, 0).
        (np.eye(2), (1.0, 0.0), (0.0, 1.0), -0.5, CASE_BOUNDARY, (1.0, 0.0)),
    ],
)
def test_cpo_step_solves_hand_solved_2d_programs(h, g, b, c, case, optimum):
    sol, step = _cpo_step(h, g, b, c)
    assert sol.case == case
    np.testing.assert_allclose(step, optimum, atol=1e-9)


def _grid_optimum(h, g, b, c):
    """Brute force: the best feasible point of a dense polar grid of the trust region, or the
    point of least linearised cost when nothing is feasible."""
    radius = np.linspace(0.0, 1.0, 801)[:, None]
    angle = np.linspace(0.0, 2 * np.pi, 4001)[None, :]
    unit = np.stack([np.cos(angle) * radius, np.sin(angle) * radius], -1).reshape(-1, 2)
    # Δ = L⁻ᵀ u with H = L Lᵀ maps the unit disk onto ΔᵀHΔ ≤ 1 = 2δ.
    points = np.linalg.solve(np.linalg.cholesky(h).T, unit.T).T
    cost = c + points @ np.asarray(b)
    feasible = cost <= 0.0
    if not feasible.any():
        return points[np.argmin(cost)], False
    value = np.where(feasible, points @ np.asarray(g), -np.inf)
    return points[np.argmax(value)], True


@pytest.mark.parametrize("seed", range(12))
def test_cpo_step_matches_brute_force_on_random_2d_programs(seed):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(2, 2))
    h = m @ m.T + 0.3 * np.eye(2)
    g, b = rng.normal(size=2), rng.normal(size=2)
    c = float(rng.normal())
    sol, step = _cpo_step(h, g, b, c)
    best, any_feasible = _grid_optimum(h, g, b, c)
    assert 0.5 * step @ h @ step <= DELTA + 1e-9  # inside the trust region
    if any_feasible:
        assert sol.case != CASE_INFEASIBLE
        assert c + b @ step <= 1e-9  # feasible for the linearised constraint
        assert g @ step >= g @ best - 1e-9  # at least as good as every grid point
        assert g @ step == pytest.approx(g @ best, abs=5e-3)
    else:
        assert sol.case == CASE_INFEASIBLE
        assert c + b @ step == pytest.approx(c + b @ best, abs=5e-3)


def test_omnisafe_dual_sign_misses_the_recovery_optimum():
    """The DECISION of cpo.py: OmniSafe's ascent-r formulas give ν* = 0 here and step out of
    the feasible set, where the derived dual lands on the optimum (−½, √3/4)."""
    sol, step = _cpo_step(H_ELLIPSE, G_DIAG, B_FIRST, 0.5, dual_sign="omnisafe")
    assert sol.case == CASE_RECOVERY and sol.nu == 0.0
    assert 0.5 + step[0] > 0.5  # linearised constraint c + b_gᵀΔ ≤ 0 violated
    sol, step = _cpo_step(H_ELLIPSE, G_DIAG, B_FIRST, 0.5)
    assert sol.nu == pytest.approx(1.0 + 0.5 / 3**0.5)  # ν* = (λ*c + r)/s, λ* = 1/√3
    assert sol.lam == pytest.approx(1 / 3**0.5)


def test_trpo_cases_step_is_the_trpo_step_and_lambda_its_inverse_length():
    sol = solve_cpo_subproblem(2.0, 0.3, 1.0, -5.0, 0.01, 1.0, 1e-6)
    assert sol.case == CASE_FEASIBLE
    assert sol.x_coef == pytest.approx(math.sqrt(2 * 0.01 / 2.0)) and sol.p_coef == 0.0
    assert sol.lam == pytest.approx(1.0 / sol.x_coef) and sol.nu == 0.0


# ---------------------------------------------------------------- FOCOPS loss
def _focops_batch(mean_shift: torch.Tensor) -> tuple[Batch, PolicyEval]:
    """Three samples, 1-D action, σ_old = σ = 1: k_t = (μ_t − μ_old,t)² / 2."""
    n = mean_shift.shape[0]
    zeros = torch.zeros(n, dtype=torch.float64)
    batch = Batch(
        obs=torch.zeros(n, 1, dtype=torch.float64),
        act=torch.zeros(n, 1, dtype=torch.float64),
        logp_old=zeros,
        adv_r=torch.tensor([1.0, -1.0, 2.0], dtype=torch.float64),
        adv_c=torch.tensor([[0.5], [1.0], [0.0]], dtype=torch.float64),
        target_v=torch.zeros(n, 2, dtype=torch.float64),
        mean_old=torch.zeros(n, 1, dtype=torch.float64),
        log_std_old=torch.zeros(1, dtype=torch.float64),
    )
    ratio = torch.tensor([1.0, 1.2, 0.5], dtype=torch.float64)
    pe = PolicyEval(ratio.log(), ratio, mean_shift[:, None], torch.zeros(1, dtype=torch.float64))
    return batch, pe


def test_focops_loss_by_hand():
    """k = (0, 0.005, 0.045): the third sample exceeds η = 0.02 and is masked.
    Â^F = (Â − ν Â^c)/(1 + ν) with ν = 1: (0.25, −1, 1). With λ_T = 1.5:
    loss = [(0 − 1.0·0.25/1.5) + (0.005 + 1.2·1/1.5) + 0] / 3 = 0.6383333…/3."""
    batch, pe = _focops_batch(torch.tensor([0.0, 0.1, 0.3], dtype=torch.float64))
    nu = torch.tensor([1.0], dtype=torch.float64)
    loss, stats = focops_actor_loss(batch, pe, nu, 1.5, 0.02, adv_norm=True)
    assert float(loss) == pytest.approx((-0.25 / 1.5 + 0.005 + 1.2 / 1.5) / 3)
    assert float(stats["focops/masked_fraction"]) == pytest.approx(1 / 3)
    assert float(stats["focops/kl_new_old"]) == pytest.approx(0.05 / 3)
    # Without the (1 + ν) normalisation (original FOCOPS): Â − νÂ^c = (0.5, −2, 2).
    loss, _ = focops_actor_loss(batch, pe, nu, 1.5, 0.02, adv_norm=False)
    assert float(loss) == pytest.approx((-0.5 / 1.5 + 0.005 + 2.4 / 1.5) / 3)


def test_focops_mask_removes_the_gradient_of_samples_beyond_eta():
    shift = torch.tensor([0.05, 0.1, 0.3], dtype=torch.float64, requires_grad=True)
    batch, pe = _focops_batch(shift)
    ratio = pe.ratio.clone().requires_grad_(True)
    pe = pe._replace(ratio=ratio)
    loss, _ = focops_actor_loss(batch, pe, torch.tensor([1.0]).double(), 1.5, 0.02, True)
    g_shift, g_ratio = torch.autograd.grad(loss, (shift, ratio))
    # dk/dμ = μ − μ_old, over |B| = 3; the masked third sample contributes nothing.
    np.testing.assert_allclose(g_shift.numpy(), [0.05 / 3, 0.1 / 3, 0.0], atol=1e-12)
    np.testing.assert_allclose(g_ratio.numpy(), [-0.25 / 4.5, 1.0 / 4.5, 0.0], atol=1e-12)


def test_focops_omnisafe_mask_keeps_the_advantage_term_of_samples_beyond_eta():
    """OmniSafe 0.5.0's loss, mean(k m) − mean(m) mean(r Â^F)/λ_T: the third sample (k > η)
    loses its KL term only, and every advantage term is weighted by the kept fraction 2/3."""
    shift = torch.tensor([0.05, 0.1, 0.3], dtype=torch.float64, requires_grad=True)
    batch, pe = _focops_batch(shift)
    ratio = pe.ratio.clone().requires_grad_(True)
    pe = pe._replace(ratio=ratio)
    nu = torch.tensor([1.0]).double()
    loss, stats = focops_actor_loss(batch, pe, nu, 1.5, 0.02, True, mask="omnisafe")
    # k = (0.00125, 0.005, 0.045), Â^F = (0.25, −1, 1), r Â^F = (0.25, −1.2, 0.5).
    expected_loss = (0.00125 + 0.005) / 3 - (2 / 3) * (-0.45 / 3) / 1.5
    assert float(loss.detach()) == pytest.approx(expected_loss)
    assert float(stats["focops/masked_fraction"]) == pytest.approx(1 / 3)
    g_shift, g_ratio = torch.autograd.grad(loss, (shift, ratio))
    np.testing.assert_allclose(g_shift.numpy(), [0.05 / 3, 0.1 / 3, 0.0], atol=1e-12)
    expected = [-(2 / 3) * a / 4.5 for a in (0.25, -1.0, 1.0)]
    np.testing.assert_allclose(g_ratio.numpy(), expected, atol=1e-12)


def test_focops_mask_must_be_a_known_one():
    with pytest.raises(ValueError, match="focops_mask"):
        FOCOPSConfig(focops_mask="batch")


# ---------------------------------------------------------------- update() on a tiny epoch
STEPS, ENVS, HORIZON = 64, 2, 8


def _tiny(algo_cls, config_cls, cost: float = 1.0, **overrides):
    config = config_cls(
        total_steps=10 * STEPS,
        steps_per_epoch=STEPS,
        batch_size=16,
        update_iters=2,
        cost_limit=(5.0,),
        **overrides,
    )
    return algo_cls(config, obs_dim=3, act_dim=2, num_envs=ENVS, num_costs=1, seed=0)


def _fill_epoch(algo, rng: np.random.Generator, cost: float) -> None:
    """Random observations and rewards, cost ``cost`` per step (Ĵ_c = HORIZON * cost)."""
    t = 0
    while not algo.epoch_ready:
        obs = rng.normal(size=(ENVS, 3)).astype(np.float32)
        action, logp = algo.act(obs)
        t += 1
        algo.record(
            Transition(
                obs=obs,
                action=action,
                logp=logp,
                reward=rng.normal(size=ENVS),
                cost=np.full((ENVS, 1), cost),
                terminated=np.zeros(ENVS, bool),
                truncated=np.full(ENVS, t % HORIZON == 0),
                next_obs=rng.normal(size=(ENVS, 3)).astype(np.float32),
            )
        )


CPO_KEYS = (
    "cpo/case",
    "cpo/q",
    "cpo/r",
    "cpo/s",
    "cpo/A",
    "cpo/B",
    "cpo/lambda_star",
    "cpo/nu_star",
    "cpo/accepted_index",
    "cpo/step_fraction",
    "cpo/step_norm",
    "cpo/grad_norm",
    "cpo/cost_grad_norm",
    "cpo/kl",
    "cpo/expected_improvement",
    "cpo/actual_improvement",
    "cpo/cost_change",
    "loss/value_reward",
    "loss/value_cost",
    "policy/kl",
)
FOCOPS_KEYS = (
    "focops/nu",
    "focops/masked_fraction",
    "focops/kl_new_old",
    "loss/policy",
    "loss/value_reward",
    "policy/kl",
    "policy/passes",
)


@pytest.mark.parametrize(("cost", "violated"), [(1.0, True), (0.0, False)])
def test_cpo_update_on_a_tiny_epoch(cost, violated):
    algo = _tiny(CPO, CPOConfig)
    rng = np.random.default_rng(0)
    theta_before = torch.cat([p.detach().reshape(-1) for p in algo.core.actor.parameters()])
    _fill_epoch(algo, rng, cost)
    stats = algo.update()
    for key in CPO_KEYS:
        assert key in stats and math.isfinite(stats[key]), key
    # c = Ĵ_c − b = 8·cost − 5 in episodic units.
    assert stats["cpo/c"] == pytest.approx(HORIZON * cost - 5.0)
    assert (stats["cpo/case"] in (CASE_INFEASIBLE, CASE_RECOVERY)) is violated
    assert stats["cpo/kl"] <= algo.config.target_kl + 1e-9
    assert stats["cpo/cost_change"] <= max(0.0, -stats["cpo/c"]) + 1e-6
    theta_after = torch.cat([p.detach().reshape(-1) for p in algo.core.actor.parameters()])
    moved = float((theta_after - theta_before).norm())
    assert moved == pytest.approx(stats["cpo/step_norm"], rel=1e-4, abs=1e-6)
    assert (moved > 0.0) is (stats["cpo/accepted_index"] > 0)


def test_focops_update_on_a_tiny_epoch_and_its_multiplier():
    algo = _tiny(FOCOPS, FOCOPSConfig)
    rng = np.random.default_rng(0)
    _fill_epoch(algo, rng, cost=1.0)  # Ĵ_c = 8 > 5: violated
    stats = algo.update()
    for key in FOCOPS_KEYS:
        assert key in stats and math.isfinite(stats[key]), key
    # The first Adam step moves ν by lr (its normalised step): 0.001 + 0.035.
    assert stats["focops/nu"] == pytest.approx(0.036, abs=1e-6)
    nus = []
    for _ in range(6):  # satisfied from now on: Ĵ_c − b = −1, −2.33, −3, −3.4, −3.67, −4.68
        _fill_epoch(algo, rng, cost=0.0)
        nus.append(algo.update()["focops/nu"])
    # Adam's momentum still raises ν once, then ν falls and is projected at 0, never below.
    np.testing.assert_allclose(nus[:4], [0.0500077, 0.0454345, 0.0301078, 0.0086106], atol=1e-6)
    assert nus[4:] == [0.0, 0.0]


def test_focops_nu_stays_in_its_bounds_with_sgd():
    algo = _tiny(FOCOPS, FOCOPSConfig, focops_nu_optimizer="sgd", nu_lr=1.0)
    rng = np.random.default_rng(1)
    _fill_epoch(algo, rng, cost=1.0)  # ν ← clip(0.001 + 1.0·(8 − 5), 0, 2) = 2
    assert algo.update()["focops/nu"] == 2.0
    _fill_epoch(algo, rng, cost=0.0)  # window mixes epochs: Ĵ_c = 4 → ν = 2 − 1 = 1
    assert algo.update()["focops/nu"] == pytest.approx(1.0)


@pytest.mark.parametrize(("algo_cls", "config_cls"), [(CPO, CPOConfig), (FOCOPS, FOCOPSConfig)])
def test_more_than_one_constraint_is_rejected(algo_cls, config_cls):
    with pytest.raises(ValueError, match="single constraint, got K=2"):
        algo_cls(config_cls(steps_per_epoch=64), obs_dim=3, act_dim=2, num_envs=2, num_costs=2)


def test_registry_and_config_validation():
    assert get_algorithm("cpo") is CPO and get_algorithm("focops") is FOCOPS
    assert CPOConfig().target_kl == 0.01 and not CPOConfig().kl_early_stop
    assert (CPOConfig().update_iters, CPOConfig().batch_size, CPOConfig().critic_lr) == (
        10,
        128,
        1e-3,
    )
    assert (FOCOPSConfig().focops_lam, FOCOPSConfig().focops_eta) == (1.5, 0.02)
    with pytest.raises(ValueError, match="target_kl"):
        CPOConfig(target_kl=0.0)
    with pytest.raises(ValueError, match="line_search_decay"):
        CPOConfig(line_search_decay=1.0)
    with pytest.raises(ValueError, match="cpo_dual_sign"):
        CPOConfig(cpo_dual_sign="paper")
    with pytest.raises(ValueError, match="focops_lam"):
        FOCOPSConfig(focops_lam=0.0)
    with pytest.raises(ValueError, match="nu_max"):
        FOCOPSConfig(nu_init=3.0)


@pytest.mark.parametrize(("algo_cls", "config_cls"), [(CPO, CPOConfig), (FOCOPS, FOCOPSConfig)])
def test_state_round_trip_continues_identically(algo_cls, config_cls):
    """Save after one epoch, load into a fresh learner: the next epoch gives the same stats."""
    algo = _tiny(algo_cls, config_cls)
    _fill_epoch(algo, np.random.default_rng(0), cost=1.0)
    algo.update()
    clone = _tiny(algo_cls, config_cls)
    clone.load_state_dict(algo.state_dict())
    assert clone.algorithm_state() == algo.algorithm_state()
    results = []
    for learner in (algo, clone):
        _fill_epoch(learner, np.random.default_rng(1), cost=1.0)
        stats = learner.update()
        stats.pop("time/update")
        results.append(stats)
    assert results[0] == results[1]


def test_cpo_keeps_theta_old_when_the_dual_degenerates(monkeypatch):
    # lambda* = 0 (possible in case 1 when CG error makes A <= 0) gives 1/lambda = inf: the
    # step is non-finite, every candidate is rejected, and theta_old must stay as it was.
    import acpo_learner.algos.cpo as cpo_module
    from acpo_learner.algos.cpo import CPOSolution

    def degenerate(*args, **kwargs):
        return CPOSolution(CASE_RECOVERY + 1, -1.0, 1.0, 0.0, 0.0, math.inf, -math.inf)

    monkeypatch.setattr(cpo_module, "solve_cpo_subproblem", degenerate)
    algo = _tiny(CPO, CPOConfig)
    theta_before = torch.cat([p.detach().reshape(-1) for p in algo.core.actor.parameters()])
    _fill_epoch(algo, np.random.default_rng(0), 1.0)
    stats = algo.update()
    theta_after = torch.cat([p.detach().reshape(-1) for p in algo.core.actor.parameters()])
    assert torch.equal(theta_after, theta_before)
    assert stats["cpo/accepted_index"] == 0
