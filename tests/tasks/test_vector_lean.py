"""The vector's lean path (envs with a ``lean_step``, HalfCheetah) against gymnasium's
wrapped ``env.step``: the same numbers, the same truncation and auto-reset."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from safe_sim_bridge.vector import VectorEnv

TASK = "SafetyHalfCheetahVelocity-v1"


def _wrapped(env: VectorEnv) -> VectorEnv:
    """``env`` stepping every env through gymnasium's wrappers (the generic path)."""
    env._lean = None
    return env


def test_halfcheetah_vector_steps_lean() -> None:
    """The benchmark task takes the lean path; a task without ``lean_step`` does not."""
    assert VectorEnv(TASK, 2, seed=0)._lean is not None
    assert VectorEnv("SafetyAntVelocity-v1", 1, seed=0)._lean is None


def test_lean_path_equals_wrapped_step_across_episode_ends() -> None:
    """2 300 vector steps of 3 envs (two time-limit truncations each, and a new epoch in
    between), with actions beyond the bounds (clipped by the vector): every array of every
    step is equal, bit for bit, to the wrapped envs' (TimeLimit counts the same steps)."""
    lean, wrapped = VectorEnv(TASK, 3, seed=4), _wrapped(VectorEnv(TASK, 3, seed=4))
    rng = np.random.default_rng(0)
    truncations = 0
    for epoch, steps in ((0, 1500), (1, 800)):
        np.testing.assert_array_equal(lean.reset_epoch(epoch), wrapped.reset_epoch(epoch))
        for t in range(steps):
            action = rng.uniform(-1.5, 1.5, (3, lean.act_dim)).astype(np.float32)
            a, b = lean.step(action), wrapped.step(action)
            for field in ("obs", "next_obs", "reward", "cost", "terminated", "truncated"):
                x, y = getattr(a, field), getattr(b, field)
                assert x.dtype == y.dtype, field
                np.testing.assert_array_equal(x, y, err_msg=f"{field}, epoch {epoch}, step {t}")
            truncations += int(a.truncated.sum())
    # each env truncates at step 1000 of epoch 0; epoch 1 restarts the count
    assert truncations == 3
    assert not lean.step(np.zeros((3, lean.act_dim))).truncated.any()


def test_lean_path_costs_by_the_speed_rule() -> None:
    """The lean step's cost is the env's own rule on the signed x-velocity: started at
    +5 m/s it costs 1, at −5 m/s (running backwards) 0, as the wrapped step's
    ``info['cost']`` says."""
    lean, wrapped = VectorEnv(TASK, 2, seed=0), _wrapped(VectorEnv(TASK, 2, seed=0))
    for env in (lean, wrapped):
        env.reset_epoch(0)
        for i, vx in enumerate((5.0, -5.0)):
            u = env.envs[i].unwrapped
            qvel = u.data.qvel.copy()
            qvel[0] = vx
            u.set_state(u.data.qpos.copy(), qvel)
    zero = np.zeros((2, lean.act_dim))
    a, b = lean.step(zero), wrapped.step(zero)
    np.testing.assert_array_equal(a.cost, [[1.0], [0.0]])
    np.testing.assert_array_equal(a.cost, b.cost)
    np.testing.assert_array_equal(a.reward, b.reward)


def test_step_before_reset_is_refused() -> None:
    """As gymnasium's OrderEnforcing does for a wrapped env."""
    env = VectorEnv(TASK, 1, seed=0)
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros((1, env.act_dim)))
