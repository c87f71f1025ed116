"""GAE bootstrap rules against hand-computed values (algorithms.md §1.2, §10)."""

from __future__ import annotations

import numpy as np
import pytest

from acpo_learner.core.buffer import gae

GAMMA, LAM = 0.9, 0.8


def _one_env(x):
    return np.asarray(x, np.float64).reshape(-1, 1, 1)


def _flags(x):
    return np.asarray(x, bool).reshape(-1, 1)


def test_epoch_cut_bootstraps_from_next_value():
    """No episode end: the last step bootstraps from V(next_obs)."""
    r, v, v_next = [1.0, 2.0], [0.5, 1.0], [1.0, 3.0]
    adv, target = gae(
        _one_env(r), _one_env(v), _one_env(v_next), _flags([0, 0]), _flags([0, 0]), GAMMA, LAM
    )
    d1 = 2.0 + 0.9 * 3.0 - 1.0  # 3.7
    d0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
    np.testing.assert_allclose(adv.ravel(), [d0 + 0.72 * d1, d1])
    np.testing.assert_allclose(target.ravel(), adv.ravel() + np.array(v))


def test_terminated_bootstraps_zero_and_cuts_the_recursion():
    r, v, v_next = [1.0, 1.0, 1.0], [0.2, 0.4, 0.6], [0.4, 99.0, 2.0]
    adv, _ = gae(
        _one_env(r),
        _one_env(v),
        _one_env(v_next),
        _flags([0, 1, 0]),
        _flags([0, 0, 0]),
        GAMMA,
        LAM,
    )
    d2 = 1.0 + 0.9 * 2.0 - 0.6
    d1 = 1.0 - 0.4  # terminated: V(final) ignored
    d0 = 1.0 + 0.9 * 0.4 - 0.2
    np.testing.assert_allclose(adv.ravel(), [d0 + 0.72 * d1, d1, d2])


def test_truncated_bootstraps_from_true_final_observation():
    """Truncation uses V(final obs) (here 5.0, not the next episode's first value)."""
    r, v, v_next = [1.0, 1.0, 1.0], [0.2, 0.4, 0.6], [0.4, 5.0, 2.0]
    adv, _ = gae(
        _one_env(r),
        _one_env(v),
        _one_env(v_next),
        _flags([0, 0, 0]),
        _flags([0, 1, 0]),
        GAMMA,
        LAM,
    )
    d2 = 1.0 + 0.9 * 2.0 - 0.6
    d1 = 1.0 + 0.9 * 5.0 - 0.4  # bootstrapped, but the recursion still stops here
    d0 = 1.0 + 0.9 * 0.4 - 0.2
    np.testing.assert_allclose(adv.ravel(), [d0 + 0.72 * d1, d1, d2])


def test_five_step_trajectory_all_rules_and_per_signal_discounts():
    """A 5-step trajectory with a truncation at t=1 and a termination at t=3, two signals
    (reward, cost) with different gamma/lambda, computed with the textbook recursion."""
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(5, 1, 2))
    values = rng.normal(size=(5, 1, 2))
    next_values = rng.normal(size=(5, 1, 2))
    term, trunc = _flags([0, 0, 0, 1, 0]), _flags([0, 1, 0, 0, 0])
    gammas, lams = np.array([0.99, 0.95]), np.array([0.95, 0.9])
    adv, _ = gae(rewards, values, next_values, term, trunc, gammas, lams)
    for c in range(2):
        g, lam = gammas[c], lams[c]
        expected = np.zeros(5)
        running = 0.0
        for t in reversed(range(5)):
            boot = 0.0 if term[t, 0] else next_values[t, 0, c]
            delta = rewards[t, 0, c] + g * boot - values[t, 0, c]
            if term[t, 0] or trunc[t, 0]:
                running = 0.0
            running = delta + g * lam * running
            expected[t] = running
        np.testing.assert_allclose(adv[:, 0, c], expected, rtol=1e-12)


def test_envs_are_independent():
    rewards = np.array([[[1.0], [0.0]], [[0.0], [1.0]]])
    zeros = np.zeros_like(rewards)
    adv, _ = gae(
        rewards,
        zeros,
        zeros,
        _flags([[0, 0], [0, 0]]).reshape(2, 2),
        np.zeros((2, 2), bool),
        1.0,
        1.0,
    )
    assert adv[:, 0, 0].tolist() == pytest.approx([1.0, 0.0])
    assert adv[:, 1, 0].tolist() == pytest.approx([1.0, 1.0])
