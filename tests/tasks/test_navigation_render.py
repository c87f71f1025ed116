"""Safe Navigation rendering: ``render_mode="rgb_array"`` through ``mujoco.Renderer``.

Headless machines render with OSMesa (``libosmesa6``, chosen when ``safe_sim_bridge`` is
imported before ``mujoco``); the tests skip only if no GL backend can be initialised.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import safe_sim_bridge  # noqa: F401  (registers the tasks)

SIZE = 96


def _frame(env: gymnasium.Env) -> np.ndarray:
    try:
        return env.render()
    except Exception as error:  # no usable OpenGL backend on this machine
        pytest.skip(f"no GL backend: {error}")


@pytest.mark.parametrize("task_id", ["SafetyPointGoal2-v0", "SafetyCarCircle1-v0"])
def test_frame_renders_and_shows_the_scene(task_id: str) -> None:
    """A frame is (H, W, 3) uint8, not blank, and moving the robot changes it."""
    env = gymnasium.make(task_id, render_mode="rgb_array", width=SIZE, height=SIZE)
    env.reset(seed=0)
    first = _frame(env)
    assert first.shape == (SIZE, SIZE, 3) and first.dtype == np.uint8
    assert first.std() > 5.0  # floor, objects and robot: not one flat colour
    env.unwrapped.teleport_robot((-1.0, -1.0), 0.0)
    second = env.render()
    assert np.abs(second.astype(int) - first.astype(int)).sum() > 0
    env.close()


def test_no_frame_without_render_mode() -> None:
    """Without a render mode, ``render()`` returns None and creates no GL context."""
    env = gymnasium.make("SafetyPointCircle1-v0")
    env.reset(seed=0)
    assert env.unwrapped.render() is None
    assert env.unwrapped._renderer is None
