"""The cost multipliers of ``algos/lagrange.py`` against hand-computed values
(``docs/algorithms.md`` §3, §4 and the golden PID table of §4)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from acpo_learner.algos.lagrange import Lagrange, PIDLagrange, combined_advantage

LIMIT = 25.0


def _pid(**overrides) -> PIDLagrange:
    """The CPPOPID defaults of §4 (K = 1), with overrides."""
    kwargs = dict(
        kp=0.1,
        ki=0.01,
        kd=0.01,
        d_delay=10,
        alpha_p=0.95,
        alpha_d=0.95,
        i_init=0.001,
        sum_norm=True,
        diff_norm=False,
        penalty_max=100.0,
    )
    kwargs.update(overrides)
    return PIDLagrange(1, **kwargs)


# ------------------------------------------------------------------------------ PID-Lagrange
def test_pid_golden_sequence():
    """§4 golden values, Ĵ_c = 40, 40, 30, 20, 20 with b = 25; P by hand: the EMA of
    e = 15, 15, 5, −5, −5 with α = 0.95 is 0.75, 1.4625, 1.639375, 1.30740625, 0.99203594."""
    pid = _pid()
    assert pid.value.tolist() == [0.0]  # OmniSafe's _cost_penalty before the first update
    rows = []
    for jc in (40.0, 40.0, 30.0, 20.0, 20.0):
        lam = pid.update(np.array([jc]), np.array([LIMIT]))
        rows.append((lam[0], pid.proportional[0], pid.integral[0], pid.derivative[0]))
    lam, p, i, d = (np.array(col) for col in zip(*rows, strict=True))
    np.testing.assert_allclose(lam, [0.246, 0.48625, 0.566988, 0.491188, 0.416679], atol=1e-6)
    np.testing.assert_allclose(p, [0.75, 1.4625, 1.639375, 1.30740625, 0.99203594], atol=1e-8)
    np.testing.assert_allclose(i, [0.151, 0.301, 0.351, 0.301, 0.251], atol=1e-12)
    np.testing.assert_allclose(d, [2.0, 3.9, 5.205, 5.94475, 6.6475125], atol=1e-9)
    np.testing.assert_allclose(lam, 0.1 * p + i + 0.01 * d, atol=1e-12)


def test_pid_derivative_compares_with_the_value_d_delay_updates_ago():
    """α_d = 0 makes J̄ = Ĵ_c, so with K_d = 1 and no P/I term λ = D exactly.

    FIFO (d_delay 2) starts as [0]: D1 = 10 − 0; D2 = 20 − 0 (FIFO [0, 10] → [10, 20]);
    D3 = 15 − 10; D4 = 40 − 20; D5 = max(0, 5 − 15) = 0 (only cost increases count).
    """
    pid = _pid(kp=0.0, ki=0.0, kd=1.0, d_delay=2, alpha_d=0.0, i_init=0.0)
    lams = [pid.update(np.array([jc]), np.array([LIMIT]))[0] for jc in (10, 20, 15, 40, 5)]
    assert lams == pytest.approx([10.0, 20.0, 5.0, 20.0, 0.0])


def test_pid_integral_is_clamped_at_zero_and_lambda_never_negative():
    pid = _pid(kp=1.0, ki=1.0, kd=0.0, alpha_p=0.0)
    lam = pid.update(np.array([20.0]), np.array([LIMIT]))  # e = −5
    assert pid.integral[0] == 0.0  # max(0, 0.001 − 5)
    assert pid.proportional[0] == -5.0
    assert lam[0] == 0.0  # max(0, −5 + 0)
    lam = pid.update(np.array([27.0]), np.array([LIMIT]))  # e = 2: I restarts from 0
    assert pid.integral[0] == pytest.approx(2.0)
    assert lam[0] == pytest.approx(1.0 * 2.0 + 2.0)


def test_pid_norm_flags_and_penalty_max():
    """diff_norm clamps I and λ to 1; penalty_max applies only without sum_norm and diff_norm."""
    big = np.array([1000.0])
    pid = _pid(diff_norm=True)
    lam = pid.update(big, np.array([LIMIT]))
    assert pid.integral[0] == 1.0 and lam[0] == 1.0
    pid = _pid(sum_norm=False, penalty_max=3.0)
    assert pid.update(big, np.array([LIMIT]))[0] == 3.0
    pid = _pid(sum_norm=True, penalty_max=3.0)  # the default: penalty_max is inert (§4 pitfall)
    # 0.1 · 0.05 · 975 + (0.001 + 9.75) + 0.01 · 50 = 15.126
    assert pid.update(big, np.array([LIMIT]))[0] == pytest.approx(15.126)


def test_pid_constraints_are_independent():
    """K = 2: each constraint follows its own K = 1 trajectory."""
    pid2 = PIDLagrange(2, 0.1, 0.01, 0.01, 10, 0.95, 0.95, 0.001)
    singles = [_pid(), _pid()]
    for jc in ([40.0, 10.0], [30.0, 60.0], [20.0, 5.0]):
        lam2 = pid2.update(np.array(jc), np.array([LIMIT, LIMIT]))
        for k in range(2):
            assert lam2[k] == pytest.approx(singles[k].update([jc[k]], [LIMIT])[0], abs=1e-15)


# ------------------------------------------------------------------------------ Lagrange
def test_adam_multiplier_two_steps_by_hand():
    """ℓ = −λe, g = −e. Step 1 (e = 15): m̂ = g, v̂ = g², λ = 0.001 + 0.035 · 15/15 = 0.036.
    Step 2 (e = −5): m = 0.9·(−1.5) + 0.1·5 = −0.85, v = 0.999·0.225 + 0.001·25 = 0.249775,
    m̂ = −0.85/0.19, v̂ = 0.249775/0.001999, λ = 0.036 − 0.035 m̂/√v̂ = 0.0500077 (momentum
    still raises λ although the cost is already below the limit)."""
    lagrange = Lagrange(1, init=0.001, lr=0.035)
    assert lagrange.update(np.array([15.0]))[0] == pytest.approx(0.036, abs=1e-9)
    assert lagrange.exp_avg[0] == pytest.approx(-1.5)
    assert lagrange.update(np.array([-5.0]))[0] == pytest.approx(0.0500077, abs=1e-7)


def test_adam_multiplier_matches_omnisafes_torch_parameter():
    """Against a torch ``Adam`` on ``nn.Parameter`` λ with loss −λe and ``clamp_(0)``."""
    rng = np.random.default_rng(0)
    errors = rng.normal(0.0, 20.0, size=(60, 3))
    errors[20:40] = -np.abs(errors[20:40])  # a feasible stretch drives λ onto the bound 0
    ours = Lagrange(3, init=0.001, lr=0.035)
    lam = torch.nn.Parameter(torch.full((3,), 0.001, dtype=torch.float64))
    opt = torch.optim.Adam([lam], lr=0.035)
    hit_zero = False
    for e in errors:
        opt.zero_grad()
        (-(lam * torch.from_numpy(e)).sum()).backward()
        opt.step()
        lam.data.clamp_(min=0.0)
        np.testing.assert_allclose(ours.update(e), lam.detach().numpy(), rtol=1e-12, atol=1e-15)
        hit_zero |= bool((ours.value == 0.0).any())
    assert hit_zero


def test_sgd_multiplier_by_hand_and_upper_bound():
    lagrange = Lagrange(1, init=0.5, lr=0.1, optimizer="sgd")
    steps = [lagrange.update(np.array([e]))[0] for e in (3.0, -10.0, 2.0)]
    assert steps == pytest.approx([0.8, 0.0, 0.2])  # 0.5 + 0.3; max(0, 0.8 − 1); 0 + 0.2
    capped = Lagrange(1, init=1.5, lr=0.1, optimizer="sgd", upper=2.0)
    assert capped.update(np.array([50.0]))[0] == 2.0


@pytest.mark.parametrize("optimizer", Lagrange.OPTIMIZERS)
def test_multipliers_are_never_negative(optimizer):
    rng = np.random.default_rng(1)
    lagrange = Lagrange(2, init=0.001, lr=0.5, optimizer=optimizer)
    pid = PIDLagrange(2, 0.1, 0.01, 0.01, 10, 0.95, 0.95, 0.001)
    for e in rng.normal(-5.0, 30.0, size=(200, 2)):
        assert (lagrange.update(e) >= 0.0).all()
        assert (pid.update(e + LIMIT, np.full(2, LIMIT)) >= 0.0).all()
        assert (pid.integral >= 0.0).all()


def test_invalid_arguments():
    with pytest.raises(ValueError, match="optimizer"):
        Lagrange(1, 0.0, 0.1, optimizer="rmsprop")
    with pytest.raises(ValueError, match="init"):
        Lagrange(1, -0.1, 0.1)


# ------------------------------------------------------------------------------ checkpoints
def _json(state: dict) -> dict:
    return json.loads(json.dumps(state, allow_nan=False))  # plain JSON values only


@pytest.mark.parametrize("optimizer", Lagrange.OPTIMIZERS)
def test_lagrange_state_round_trip(optimizer):
    rng = np.random.default_rng(2)
    errors = rng.normal(0.0, 10.0, size=(8, 2))
    original = Lagrange(2, init=0.001, lr=0.035, optimizer=optimizer)
    for e in errors[:3]:
        original.update(e)
    restored = Lagrange(2, init=0.001, lr=0.035, optimizer=optimizer)
    restored.load_state_dict(_json(original.state_dict()))
    for e in errors[3:]:
        assert original.update(e).tolist() == restored.update(e).tolist()
    with pytest.raises(ValueError, match="shape"):
        Lagrange(3, 0.001, 0.035).load_state_dict(original.state_dict())


def test_pid_state_round_trip_keeps_the_derivative_history():
    rng = np.random.default_rng(3)
    costs = rng.uniform(0.0, 60.0, size=(30, 2))
    limits = np.full(2, LIMIT)
    make = lambda: PIDLagrange(2, 0.1, 0.01, 0.5, 4, 0.9, 0.5, 0.001)  # noqa: E731
    original, fresh = make(), make()
    for jc in costs[:12]:
        original.update(jc, limits)
    restored = make()
    restored.load_state_dict(_json(original.state_dict()))
    differs = False
    for jc in costs[12:]:
        expected = original.update(jc, limits)
        assert restored.update(jc, limits).tolist() == expected.tolist()
        differs |= not np.allclose(fresh.update(jc, limits), expected)
    assert differs  # the state matters: a fresh controller gives other multipliers
    assert len(restored.history) == 4


def test_combined_advantage_by_hand():
    adv_r = torch.tensor([1.0, -2.0])
    adv_c = torch.tensor([[2.0, 1.0], [0.0, -4.0]])
    lam = torch.tensor([0.5, 0.25])
    # (1 − 0.5·2 − 0.25·1)/1.75, (−2 − 0 + 0.25·4)/1.75
    expected = torch.tensor([-0.25 / 1.75, -1.0 / 1.75])
    torch.testing.assert_close(combined_advantage(adv_r, adv_c, lam), expected)
    assert math.isclose(float(combined_advantage(adv_r, adv_c[:, :1], lam[:1] * 0)[1]), -2.0)
