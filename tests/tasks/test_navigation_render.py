"""Safe Navigation rendering: ``render_mode="rgb_array"`` through ``mujoco.Renderer``.

MuJoCo fixes its GL backend when ``mujoco`` is first imported, and a failing GLFW start can
abort the whole process. So the frames are rendered in a fresh interpreter that imports
``safe_sim_bridge`` first, with ``MUJOCO_GL`` and any display removed from its environment:
that exercises the headless choice (OSMesa, ``libosmesa6``) end to end. The test skips only
if that interpreter reports that no GL backend could be initialised.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium
import pytest

import safe_sim_bridge  # noqa: F401  (registers the tasks)

SIZE = 96
#: Exit status of the child when the GL backend cannot be initialised.
NO_GL = 3

_CHILD = f"""
import json, sys
import numpy as np
import gymnasium
import safe_sim_bridge
out = {{}}
for task_id in ("SafetyPointGoal2-v0", "SafetyCarCircle1-v0"):
    env = gymnasium.make(task_id, render_mode="rgb_array", width={SIZE}, height={SIZE})
    env.reset(seed=0)
    try:
        first = env.render()
    except Exception as error:
        if "MUJOCO_GL is unset" in str(error):
            raise  # our headless choice did not happen: a failure, not a missing backend
        print(repr(error)); sys.exit({NO_GL})
    env.unwrapped.teleport_robot((-1.0, -1.0), 0.0)
    second = env.render()
    env.close()
    out[task_id] = {{
        "shape": list(first.shape), "dtype": str(first.dtype), "std": float(first.std()),
        "changed": int(np.abs(second.astype(int) - first.astype(int)).sum()),
    }}
print(json.dumps(out))
"""


def test_frames_render_headless_and_show_the_scene() -> None:
    """A frame is (H, W, 3) uint8, not blank (floor, objects, robot), and moving the robot
    changes it; with no display the backend is chosen by ``import safe_sim_bridge``."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    env.pop("WAYLAND_DISPLAY", None)
    env.pop("PYOPENGL_PLATFORM", None)
    child = subprocess.run(
        [sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=120
    )
    if child.returncode == NO_GL:
        pytest.skip(f"no GL backend: {child.stdout.strip()}")
    assert child.returncode == 0, child.stderr[-2000:]
    frames = json.loads(child.stdout.strip().splitlines()[-1])
    for task_id, frame in frames.items():
        assert frame["shape"] == [SIZE, SIZE, 3] and frame["dtype"] == "uint8", task_id
        assert frame["std"] > 5.0, task_id
        assert frame["changed"] > 0, task_id


def test_no_frame_without_render_mode() -> None:
    """Without a render mode, ``render()`` returns None and creates no GL context."""
    env = gymnasium.make("SafetyPointCircle1-v0")
    env.reset(seed=0)
    assert env.unwrapped.render() is None
    assert env.unwrapped._renderer is None
