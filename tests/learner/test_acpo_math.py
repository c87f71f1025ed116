"""ACPO's slack/multiplier algebra against the known answers of ``algorithms.md`` §2.8."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from acpo_learner.algos.acpo import (
    ACPOConfig,
    ADMMState,
    acpo_actor_loss,
    admm_step,
    preset_config,
    proximal_term,
    sigma_at,
    xi_branch,
    xi_star,
)
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.losses import pessimistic_cost_surrogate

# The golden values are the ACPO code's recursion (ρ 0.01, ϑ 0.1, ϱ 2e-4, σ ≡ 5, ξ₀ = −L̂₀).
GOLDEN_CONFIG = ACPOConfig(
    rho=0.01,
    xi_lr=0.1,
    lambda_lr=2e-4,
    lambda_init=0.001,
    sigma_schedule="constant",
    xi_init="neg_residual",
)


@pytest.mark.parametrize(
    ("residual", "lam", "rho", "sigma", "expected"),
    [
        (25.0, 0.001, 0.01, 5.0, 0.0),
        (-10.0, 0.001, 0.01, 5.0, 9.9),
        (-10.0, 0.2, 0.01, 5.0, 0.0),
        (200.0, 0.0, 0.01, 1.0, -100.0),
        (3.0, -0.05, 0.01, 5.0, 2.0),
    ],
)
def test_xi_star_reference_vectors(residual, lam, rho, sigma, expected):
    """§2.8 closed-form vectors (L̂, λ, ρ, σ) -> ξ*."""
    assert xi_star(residual, lam, rho, sigma) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_xi_star_minimises_the_slack_objective(seed):
    """Eq. 96 equals brute-force minimisation of eq. 91 over a fine grid."""
    rng = np.random.default_rng(seed)
    residual = rng.uniform(-300, 300)
    lam = rng.uniform(-2, 2)
    rho = 10 ** rng.uniform(-3, -1)
    sigma = rng.uniform(0.1, 10)

    def objective(xi):
        return sigma * np.maximum(0.0, -xi) + 0.5 * rho * (residual + xi + lam / rho) ** 2

    closed = float(xi_star(residual, lam, rho, sigma))
    grid = np.linspace(closed - 50.0, closed + 50.0, 2_000_001)  # step 5e-5 around the answer
    wide = np.linspace(-2000.0, 2000.0, 400_001)
    best = min(grid[np.argmin(objective(grid))], wide[np.argmin(objective(wide))], key=objective)
    assert objective(closed) <= objective(best) + 1e-9
    assert closed == pytest.approx(best, abs=1e-3)


def test_xi_branch_labels():
    assert xi_branch(-10.0, 0.001, 0.01, 5.0) == 1.0  # u > 0
    assert xi_branch(25.0, 0.001, 0.01, 5.0) == 0.0  # −σ/ρ ≤ u ≤ 0
    assert xi_branch(200.0, 0.0, 0.01, 1.0) == -1.0  # u < −σ/ρ


def test_golden_recursion_table():
    """§2.8 table: L̂ = 25 for epochs 0–4, then −10; σ constant 5, xi_init = neg_residual."""
    state = ADMMState(xi=np.zeros(1), lam=np.full(1, 0.001), initialized=False)
    rows = {}
    for epoch in range(10):
        residual = np.array([25.0 if epoch < 5 else -10.0])
        state, info = admm_step(state, residual, GOLDEN_CONFIG, sigma=5.0)
        rows[epoch] = (info["xi_star"][0], state.xi[0], state.lam[0], info["w"][0])
    golden = {
        0: (0.0, -22.5, 0.0015, 0.0265),
        1: (0.0, -20.25, 0.00245, 0.04995),
        4: (0.0, -14.7623, 0.007572, 0.10995),
        5: (9.2428, -12.3617, 0.003100, -0.22052),
        9: (10.7813, -4.5674, -0.010726, -0.15640),
    }
    for epoch, expected in golden.items():
        got = rows[epoch]
        assert got[0] == pytest.approx(expected[0], abs=1e-4), epoch
        assert got[1] == pytest.approx(expected[1], abs=1e-4), epoch
        assert got[2] == pytest.approx(expected[2], abs=1e-6), epoch
        assert got[3] == pytest.approx(expected[3], abs=1e-5), epoch


def test_one_admm_step_by_hand():
    """One step with ξ already initialised, every quantity computed by hand."""
    config = ACPOConfig(rho=0.02, xi_lr=0.5, lambda_lr=0.01, lambda_init=0.1)
    state = ADMMState(xi=np.array([2.0]), lam=np.array([0.1]), initialized=True)
    # L̂ = −4: u = 4 − 0.1/0.02 = −1 ≤ 0 and u + σ/ρ = −1 + 250 > 0, so ξ* = 0.
    new, info = admm_step(state, np.array([-4.0]), config, sigma=5.0)
    assert info["xi_star"][0] == pytest.approx(0.0)
    assert new.xi[0] == pytest.approx(0.5 * 2.0 + 0.5 * 0.0)  # 1.0
    assert new.lam[0] == pytest.approx(0.1 + 0.01 * (-4.0 + 1.0))  # 0.07
    assert info["w"][0] == pytest.approx(0.07 + 0.02 * (-4.0 + 1.0))  # 0.01


def test_exact_admm_keeps_lambda_in_zero_sigma():
    """ϑ = 1, ϱ = ρ: ξ stays 0 and λ = 0.251, …, 1.251, then falls by 0.1 per epoch."""
    config = ACPOConfig(
        rho=0.01,
        xi_lr=1.0,
        lambda_lr=0.01,
        lambda_init=0.001,
        sigma_schedule="constant",
        xi_init="zero",
    )
    state = ADMMState(xi=np.zeros(1), lam=np.full(1, 0.001), initialized=False)
    lams = []
    for epoch in range(12):
        residual = np.array([25.0 if epoch < 5 else -10.0])
        state, _ = admm_step(state, residual, config, sigma=5.0)
        lams.append(state.lam[0])
        assert 0.0 <= state.lam[0] <= 5.0
    np.testing.assert_allclose(lams[:5], [0.251, 0.501, 0.751, 1.001, 1.251], atol=1e-9)
    np.testing.assert_allclose(np.diff(lams[5:]), -0.1, atol=1e-9)


def test_sigma_schedule():
    config = ACPOConfig(  # the paper's warm-up
        sigma_schedule="linear_warmup",
        sigma_init=1.0,
        sigma_max=5.0,
        sigma_warmup_epochs=50,
        sigma_hold_epochs=0,
    )
    assert sigma_at(config, 0) == pytest.approx(1.0)
    assert sigma_at(config, 1) == pytest.approx(1.08)
    assert sigma_at(config, 50) == pytest.approx(5.0)
    assert sigma_at(config, 500) == pytest.approx(5.0)
    # the default: held at 0.5 for 10 epochs, then 0.5 -> 20 over 10
    default = [sigma_at(ACPOConfig(), k) for k in (0, 10, 11, 20, 100)]
    assert default == pytest.approx([0.5, 0.5, 2.45, 20.0, 20.0])
    assert sigma_at(preset_config("paper"), 0) == pytest.approx(1.0)
    assert sigma_at(preset_config("paper"), 50) == pytest.approx(5.0)
    assert sigma_at(preset_config("acpo-code"), 0) == pytest.approx(5.0)


def test_lambda_projection():
    config = dataclasses.replace(GOLDEN_CONFIG, lambda_projection="zero_sigma")
    state = ADMMState(xi=np.zeros(1), lam=np.zeros(1), initialized=True)
    new, _ = admm_step(state, np.array([-1e6]), config, sigma=5.0)
    assert new.lam[0] == 0.0
    new, _ = admm_step(state, np.array([1e9]), config, sigma=5.0)
    assert new.lam[0] == 5.0


def _minibatch(rng: np.random.Generator, size: int = 16, k: int = 1) -> Batch:
    t = lambda *shape: torch.tensor(rng.normal(size=shape), dtype=torch.float64)  # noqa: E731
    return Batch(
        t(size, 3),
        t(size, 2),
        t(size),
        t(size),
        t(size, k),
        t(size, 1 + k),
        t(size, 2),
        torch.zeros(2, dtype=torch.float64),
    )


def test_quadratic_gradient_is_w_times_cost_surrogate_gradient():
    """§2.2: ∇Loss = −κ∇S_r + κ w_B ∇S_c with w_B = λ + ρ(L̂_c(θ;B) + ξ) (finite check)."""
    rng = np.random.default_rng(0)
    mb = _minibatch(rng)
    config = ACPOConfig(rho=0.05, surrogate_scale=1.0, policy_slack="fixed")
    offset, xi, lam = (torch.tensor([v], dtype=torch.float64) for v in (3.0, -1.0, 0.2))
    logp = torch.tensor(rng.normal(scale=0.1, size=16), requires_grad=True)
    pe = PolicyEval(logp, torch.exp(logp - mb.logp_old), None, None)
    loss, _ = acpo_actor_loss(mb, pe, config, offset + xi + lam / config.rho)
    (grad_loss,) = torch.autograd.grad(loss, logp)

    logp2 = logp.detach().clone().requires_grad_(True)
    ratio = torch.exp(logp2 - mb.logp_old)
    from acpo_learner.algos.losses import clipped_reward_surrogate

    s_r = clipped_reward_surrogate(ratio, mb.adv_r, config.clip)
    s_c = pessimistic_cost_surrogate(ratio, mb.adv_c, config.clip)
    (g_r,) = torch.autograd.grad(s_r, logp2, retain_graph=True)
    (g_c,) = torch.autograd.grad(s_c.sum(), logp2)
    w = lam + config.rho * (s_c.detach() + offset + xi)
    torch.testing.assert_close(grad_loss, -g_r + w * g_c)


def test_pessimistic_cost_clip_gradient():
    """§10: for A_c > 0 and r > 1+ε the gradient flows; for r < 1−ε it is 0."""
    adv = torch.tensor([[1.0]])
    for r0, flows in ((1.5, True), (0.5, False)):
        ratio = torch.tensor([r0], requires_grad=True)
        (g,) = torch.autograd.grad(pessimistic_cost_surrogate(ratio, adv, 0.2).sum(), ratio)
        assert (g.abs() > 0).item() is flows


@pytest.mark.parametrize("sigma", [0.5, 5.0])
def test_exact_slack_term_is_the_minimum_over_the_slack(sigma):
    """policy_slack='exact': Φ(u) = min_ξ σ max(0, −ξ) + ρ/2 (u + ξ)² (checked on a fine grid
    of ξ) and its slope is w = clip(ρu, 0, σ), never negative, at most σ."""
    rho = 0.1
    u = torch.linspace(-120.0, 120.0, 49, dtype=torch.float64)
    value, w = proximal_term(u, rho, sigma, exact=True)
    xi = torch.linspace(-300.0, 300.0, 600_001, dtype=torch.float64)
    for ui, vi in zip(u, value, strict=True):
        brute = (sigma * torch.clamp(-xi, min=0.0) + 0.5 * rho * (ui + xi) ** 2).min()
        assert float(vi) == pytest.approx(float(brute), abs=1e-6)
    torch.testing.assert_close(w, torch.clamp(rho * u, 0.0, sigma))
    u_grad = u.clone().requires_grad_()
    (slope,) = torch.autograd.grad(proximal_term(u_grad, rho, sigma, True)[0].sum(), u_grad)
    torch.testing.assert_close(slope, w)


def test_fixed_slack_term_is_the_admm_square():
    u = torch.tensor([-3.0, 0.5, 40.0])
    value, w = proximal_term(u, 0.1, 5.0, exact=False)
    torch.testing.assert_close(value, 0.05 * u * u)
    torch.testing.assert_close(w, 0.1 * u)


def test_presets_are_the_published_variants():
    from acpo_learner.algos.acpo import PRESETS, preset_config

    code = preset_config("acpo-code")
    assert (code.rho, code.xi_lr, code.lambda_lr, code.sigma_max) == (0.01, 0.1, 0.0002, 5.0)
    assert code.sigma_schedule == "constant" and code.xi_init == "neg_residual"
    assert code.policy_slack == "fixed" and code.admm_update == "per_epoch"
    paper = preset_config("paper", total_steps=123)
    assert paper.admm_update == "per_pass" and paper.xi_init == "zero"
    assert paper.surrogate_scale == pytest.approx(1.0 / (1.0 - paper.gamma))
    assert paper.total_steps == 123  # overrides win
    assert preset_config("default") == ACPOConfig()
    for values in PRESETS.values():  # every key is a field (a typo would be ignored otherwise)
        assert set(values) <= set(ACPOConfig.__dataclass_fields__)
    with pytest.raises(ValueError, match="unknown ACPO preset"):
        preset_config("fastest")


def test_sigma_hold_then_ramp():
    """σ stays at σ_0 for the hold epochs, then ramps at (σ_max − σ_0)/W per epoch."""
    config = ACPOConfig(
        sigma_schedule="linear_warmup",
        sigma_init=0.5,
        sigma_max=20.0,
        sigma_hold_epochs=10,
        sigma_warmup_epochs=10,
    )
    assert [sigma_at(config, k) for k in (0, 9, 10)] == pytest.approx([0.5, 0.5, 0.5])
    assert sigma_at(config, 11) == pytest.approx(2.45)
    assert sigma_at(config, 15) == pytest.approx(10.25)
    assert [sigma_at(config, k) for k in (20, 21, 1000)] == pytest.approx([20.0] * 3)
