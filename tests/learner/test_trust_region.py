"""Trust-region machinery (``algos/trust_region.py``) against direct computations."""

from __future__ import annotations

import copy
import functools
import math

import numpy as np
import pytest
import torch

from acpo_learner.algos.trust_region import (
    Candidate,
    accepts,
    backtracking_line_search,
    conjugate_gradient,
    flat_grad,
    flat_params,
    gaussian_fisher_vector_product,
    kl_hessian_vector_product,
    set_flat_params_,
)
from acpo_learner.core import dense
from acpo_learner.core.networks import GaussianActor, gaussian_kl


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    m = rng.normal(size=(n, n))
    return m @ m.T + 0.5 * np.eye(n)


@pytest.mark.parametrize("seed", range(10))
def test_conjugate_gradient_matches_a_direct_solve(seed):
    rng = np.random.default_rng(seed)
    n = 8
    h = _spd(rng, n)
    b = rng.normal(size=n)
    h_t = torch.tensor(h)
    x = conjugate_gradient(lambda v: h_t @ v, torch.tensor(b), iters=3 * n, residual_tol=1e-24)
    np.testing.assert_allclose(x.numpy(), np.linalg.solve(h, b), rtol=1e-8, atol=1e-10)


def test_conjugate_gradient_one_iteration_is_the_exact_line_minimiser():
    """After one iteration x = (bᵀb / bᵀHb) b: the minimiser of ½xᵀHx − bᵀx along b."""
    h = torch.tensor([[2.0, 1.0], [1.0, 3.0]], dtype=torch.float64)
    b = torch.tensor([1.0, 2.0], dtype=torch.float64)
    x = conjugate_gradient(lambda v: h @ v, b, iters=1, residual_tol=0.0)
    # bᵀb = 5, Hb = (4, 7), bᵀHb = 18
    torch.testing.assert_close(x, b * 5.0 / 18.0)


def test_conjugate_gradient_stops_on_the_residual_tolerance():
    """A tolerance above ‖b‖² returns x = 0 without a single product; an exact solve stops."""
    calls = []

    def fvp(v: torch.Tensor) -> torch.Tensor:
        calls.append(1)
        return 4.0 * v

    b = torch.tensor([3.0, 4.0], dtype=torch.float64)
    assert conjugate_gradient(fvp, b, iters=10, residual_tol=26.0).tolist() == [0.0, 0.0]
    assert calls == []
    x = conjugate_gradient(fvp, b, iters=10, residual_tol=1e-20)
    torch.testing.assert_close(x, b / 4.0)
    assert len(calls) == 1  # H = 4 I is solved exactly by the first step


def _tiny_actor(hidden: tuple[int, ...] = (5,)) -> tuple[GaussianActor, torch.Tensor]:
    torch.manual_seed(0)
    actor = GaussianActor(3, 2, hidden).double()
    with torch.no_grad():
        actor.log_std.copy_(torch.tensor([-0.3, 0.4]))
    obs = torch.randn(11, 3, dtype=torch.float64)
    return actor, obs


def _kl_of_flat(actor, obs, mean_old, log_std_old):
    names = [n for n, _ in actor.named_parameters()]
    shapes = [p.shape for p in actor.parameters()]
    sizes = [p.numel() for p in actor.parameters()]

    def kl(theta: torch.Tensor) -> torch.Tensor:
        chunks = theta.split(sizes)
        params = {n: c.view(s) for n, c, s in zip(names, chunks, shapes, strict=True)}
        mean, log_std = torch.func.functional_call(actor, params, (obs,))
        return gaussian_kl(mean_old, log_std_old, mean, log_std).mean()

    return kl


@pytest.mark.parametrize(
    "product",
    [
        gaussian_fisher_vector_product,
        # blocks of 4 states over 11: two full blocks and a short one
        functools.partial(gaussian_fisher_vector_product, block_rows=4),
        functools.partial(gaussian_fisher_vector_product, block_rows=1),
        kl_hessian_vector_product,
    ],
    ids=["fisher", "fisher-blocks-of-4", "fisher-blocks-of-1", "kl-hessian"],
)
@pytest.mark.parametrize("hidden", [(), (5,), (5, 4), (5, 4, 3)], ids=lambda h: f"hidden{h}")
def test_fisher_vector_product_matches_the_explicit_kl_hessian(product, hidden):
    actor, obs = _tiny_actor(hidden)
    with torch.no_grad():
        mean_old, log_std_old = actor(obs)
        log_std_old = log_std_old.clone()
    damping = 0.1
    fvp = product(actor, obs, mean_old, log_std_old, damping)
    theta = flat_params(list(actor.parameters()))
    hessian = torch.autograd.functional.hessian(
        _kl_of_flat(actor, obs, mean_old, log_std_old), theta
    )
    rng = torch.Generator().manual_seed(1)
    for _ in range(3):
        v = torch.randn(theta.numel(), generator=rng, dtype=torch.float64)
        torch.testing.assert_close(fvp(v), hessian @ v + damping * v, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("block_rows", [11, 4, 100])
def test_fisher_vector_product_equals_the_analytic_gaussian_fisher(block_rows):
    """At θ_old the KL Hessian is Jᵀ diag(σ⁻², 2) J / N, J the Jacobian of (mean, log_std)."""
    actor, obs = _tiny_actor()
    n = obs.shape[0]
    with torch.no_grad():
        mean_old, log_std_old = actor(obs)
        log_std_old = log_std_old.clone()
    params = list(actor.parameters())
    theta = flat_params(params)
    names = [name for name, _ in actor.named_parameters()]
    sizes = [p.numel() for p in params]

    def outputs(flat: torch.Tensor) -> torch.Tensor:
        chunks = {
            k: c.view_as(p) for k, c, p in zip(names, flat.split(sizes), params, strict=True)
        }
        mean, log_std = torch.func.functional_call(actor, chunks, (obs,))
        return torch.cat([mean.reshape(-1), log_std])

    jac = torch.autograd.functional.jacobian(outputs, theta)  # (N*A + A, P)
    inv_var = torch.exp(-2.0 * log_std_old)
    weights = torch.cat([inv_var.repeat(n) / n, torch.full((2,), 2.0, dtype=torch.float64)])
    fisher = jac.T @ (weights[:, None] * jac)
    fvp = gaussian_fisher_vector_product(
        actor, obs, mean_old, log_std_old, damping=0.0, block_rows=block_rows
    )
    v = torch.randn(theta.numel(), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    torch.testing.assert_close(fvp(v), fisher @ v, rtol=1e-9, atol=1e-12)


def test_fisher_vector_product_in_blocks_equals_one_block_in_float32():
    """The product of the default blocks over a batch of several blocks (and a short last
    one) equals the whole-batch product to float32 rounding, and leaves ``v`` untouched."""
    torch.manual_seed(3)
    actor = GaussianActor(17, 6, (64, 64))
    obs = torch.randn(5000, 17)
    with torch.no_grad():
        mean_old, log_std_old = actor(obs)
    whole = gaussian_fisher_vector_product(actor, obs, mean_old, log_std_old, 0.1, 5000)
    blocked = gaussian_fisher_vector_product(actor, obs, mean_old, log_std_old, 0.1, 2048)
    v = torch.randn(flat_params(list(actor.parameters())).numel())
    kept = v.clone()
    expected = whole(v)
    torch.testing.assert_close(
        blocked(v), expected, rtol=1e-5, atol=1e-6 * float(expected.abs().max())
    )
    assert torch.equal(v, kept)
    with pytest.raises(ValueError, match="block_rows"):
        gaussian_fisher_vector_product(actor, obs, mean_old, log_std_old, 0.1, 0)


@pytest.mark.parametrize("onednn", [True, False], ids=["onednn", "addmm"])
@pytest.mark.parametrize("hidden", [(64, 64), (64,), (32, 48, 40)], ids=lambda h: f"hidden{h}")
def test_fisher_vector_product_in_float32_matches_float64(monkeypatch, onednn, hidden):
    """The float32 product, on oneDNN's or on ``addmm``'s kernels, equals the float64 one of
    the same actor and states to float32 rounding: what runs in training is checked, not only
    the float64 path of the exact references."""
    if onednn and not dense.onednn_available():
        pytest.skip("this torch has no oneDNN linear")
    monkeypatch.setattr(dense, "_available", onednn)
    calls = []
    monkeypatch.setattr(dense, "_probe", lambda: calls.append(1) or onednn)
    torch.manual_seed(4)
    actor = GaussianActor(17, 6, hidden)
    with torch.no_grad():
        actor.log_std.uniform_(-1.0, 0.3)
    obs = torch.randn(4500, 17)  # two blocks of 2 048 and a short one
    with torch.no_grad():
        mean_old, log_std_old = actor(obs)
    fvp32 = gaussian_fisher_vector_product(actor, obs, mean_old, log_std_old, 0.1)
    actor64 = copy.deepcopy(actor).double()
    obs64, log_std64 = obs.double(), log_std_old.double()
    fvp64 = gaussian_fisher_vector_product(actor64, obs64, mean_old.double(), log_std64, 0.1)
    v = torch.randn(flat_params(list(actor.parameters())).numel())
    expected = fvp64(v.double())
    with torch.profiler.profile() as prof:
        got = fvp32(v)
    onednn_calls = sum(
        e.count for e in prof.key_averages() if e.key.startswith("mkldnn::_linear_pointwise")
    )
    assert (onednn_calls > 0) == onednn
    assert got.dtype == torch.float32
    torch.testing.assert_close(
        got.double(), expected, rtol=1e-4, atol=1e-5 * float(expected.abs().max())
    )
    assert calls == []  # the availability was not probed again


def test_flat_parameter_helpers_round_trip():
    actor, obs = _tiny_actor()
    params = list(actor.parameters())
    theta = flat_params(params)
    assert theta.numel() == sum(p.numel() for p in params)
    shifted = theta + torch.arange(theta.numel(), dtype=theta.dtype)
    set_flat_params_(params, shifted)
    torch.testing.assert_close(flat_params(params), shifted)
    # log_std is the first parameter: its second entry got + 1.
    assert float(actor.log_std.detach()[1]) == pytest.approx(float(theta[1]) + 1.0)
    with pytest.raises(ValueError, match="entries"):
        set_flat_params_(params, theta[:-1])
    mean, log_std = actor(obs)
    out = mean.sum() + 3.0 * log_std.sum()
    grads = torch.autograd.grad(out, params, retain_graph=True)
    torch.testing.assert_close(flat_grad(out, params), torch.cat([g.reshape(-1) for g in grads]))
    # A parameter the output ignores gets a zero gradient block.
    g = flat_grad(actor.log_std.sum(), params)
    assert g[:2].tolist() == [1.0, 1.0] and float(g[2:].abs().sum()) == 0.0


# ---------------------------------------------------------------- line search
GOOD = Candidate(reward_improvement=0.1, cost_change=0.0, kl=0.005)


@pytest.mark.parametrize(
    ("candidate", "require_improvement", "expected"),
    [
        (GOOD, True, True),
        (Candidate(float("nan"), 0.0, 0.005), False, False),  # (i) non-finite loss
        (Candidate(0.1, 0.0, float("inf")), False, False),  # (i) non-finite KL
        (Candidate(-0.1, 0.0, 0.005), True, False),  # (ii) reward got worse
        (Candidate(-0.1, 0.0, 0.005), False, True),  # (ii) not required (cases 0, 1)
        (Candidate(0.1, 0.3, 0.005), True, False),  # (iii) cost grew beyond the tolerance
        (Candidate(0.1, 0.2, 0.005), True, True),  # (iii) exactly at the tolerance
        (Candidate(0.1, 0.0, 0.011), True, False),  # (iv) outside the trust region
        (Candidate(0.1, 0.0, 0.01), True, True),  # (iv) on its boundary
    ],
)
def test_acceptance_rule(candidate, require_improvement, expected):
    assert accepts(candidate, 0.01, 0.2, require_improvement) is expected


def _scripted(candidates: list[Candidate]):
    fractions: list[float] = []

    def evaluate(fraction: float) -> Candidate:
        fractions.append(fraction)
        return candidates[len(fractions) - 1]

    return evaluate, fractions


def test_line_search_accepts_the_first_acceptable_fraction():
    too_far = Candidate(0.3, 0.0, 0.05)
    evaluate, fractions = _scripted([too_far, too_far, GOOD, GOOD])
    result = backtracking_line_search(evaluate, 20, 0.8, 0.01, 0.0, True)
    assert fractions == pytest.approx([1.0, 0.8, 0.64])  # stops at the first acceptable one
    assert result.accepted_index == 3
    assert result.step_fraction == pytest.approx(0.64)
    assert result.candidate == GOOD and result.evaluations == 3


def test_line_search_returns_the_zero_step_when_nothing_is_acceptable():
    worse = Candidate(-1.0, 0.0, 0.001)
    evaluate, fractions = _scripted([worse] * 5)
    result = backtracking_line_search(evaluate, 5, 0.5, 0.01, 0.0, True)
    assert fractions == pytest.approx([1.0, 0.5, 0.25, 0.125, 0.0625])
    assert (result.accepted_index, result.step_fraction) == (0, 0.0)
    assert result.candidate == worse and result.evaluations == 5
    # The same candidates pass where the reward check is off (recovery cases).
    evaluate, _ = _scripted([worse] * 5)
    assert backtracking_line_search(evaluate, 5, 0.5, 0.01, 0.0, False).accepted_index == 1


def test_line_search_on_a_quadratic_model_finds_the_largest_safe_fraction():
    """KL(β^j) = 0.04 β^{2j} (quadratic model): the first fraction with KL ≤ 0.01 is
    0.8^4 = 0.4096 (0.8^3 = 0.512 gives 0.0105)."""

    def evaluate(fraction: float) -> Candidate:
        return Candidate(fraction, -fraction, 0.04 * fraction**2)

    result = backtracking_line_search(evaluate, 20, 0.8, 0.01, 0.0, True)
    assert result.accepted_index == 5
    assert result.step_fraction == pytest.approx(0.8**4)
    assert math.isclose(result.candidate.kl, 0.04 * 0.8**8)
