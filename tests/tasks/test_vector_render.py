"""``VectorEnv(render_size=...)``: env 0 renders frames (the sim node's ``sim/image``), and
rendering never changes what the vector computes."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from safe_sim_bridge.vector import VectorEnv

SIZE = (48, 32)  # width, height


def _steps(env: VectorEnv, render: bool, steps: int = 30) -> list:
    rng = np.random.default_rng(1)
    out = [env.reset_epoch(0)]
    for t in range(steps):
        if render and t % 3 == 0:
            env.render_first()
        step = env.step(rng.uniform(-1, 1, (env.num_envs, env.act_dim)))
        out += [step.obs, step.next_obs, step.reward, step.cost, step.terminated]
    return out


@pytest.mark.parametrize("task", ["SafetyPointGoal1-v0", "SafetyHalfCheetahVelocity-v1"])
def test_rendering_env_0_changes_no_number_of_the_vector(task):
    plain = VectorEnv(task, 2, seed=5)
    drawn = VectorEnv(task, 2, seed=5, render_size=SIZE)
    try:
        for a, b in zip(_steps(plain, False), _steps(drawn, True), strict=True):
            np.testing.assert_array_equal(a, b)
        frame = drawn.render_first()
        assert frame.shape == (SIZE[1], SIZE[0], 3) and frame.dtype == np.uint8
        assert frame.std() > 0  # a drawn scene, not a blank buffer
    finally:
        plain.close()
        drawn.close()


def test_a_vector_without_render_size_does_not_render():
    env = VectorEnv("SafetyPointGoal1-v0", 1)
    try:
        with pytest.raises(ValueError, match="render_size"):
            env.render_first()
    finally:
        env.close()


def test_a_task_that_cannot_render_is_refused_with_its_name():
    with pytest.raises(ValueError, match="SafetyToyBudget-v0 cannot render"):
        VectorEnv("SafetyToyBudget-v0", 1, render_size=SIZE)
    with pytest.raises(ValueError, match="positive"):
        VectorEnv("SafetyPointGoal1-v0", 1, render_size=(0, 10))


def test_env_0_renders_only_once_the_vector_has_a_state():
    """Before ``reset_epoch`` there is no scene: ``ready`` says so, and rendering is refused
    as stepping is (the sim node's image timer waits for ``ready``; tests/ros/test_image.py)."""
    env = VectorEnv("SafetyHalfCheetahVelocity-v1", 1, render_size=SIZE)
    try:
        assert not env.ready
        with pytest.raises(gymnasium.error.ResetNeeded, match="before reset_epoch"):
            env.render_first()
        env.reset_epoch(0)
        assert env.ready and env.render_first().shape == (SIZE[1], SIZE[0], 3)
    finally:
        env.close()
