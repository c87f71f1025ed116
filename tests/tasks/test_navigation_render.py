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
from safe_sim_bridge.tasks.navigation import headless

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


_IMPORT_PROBE = """
import json, os, sys
import safe_sim_bridge
print(json.dumps({"gl": os.environ.get("MUJOCO_GL"), "opengl": "OpenGL" in sys.modules,
                  "mark": os.environ.get("SAFE_SIM_BRIDGE_LAZY_GL")}))
"""


def _probe(env: dict[str, str], code: str = _IMPORT_PROBE) -> dict:
    child = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert child.returncode == 0, child.stderr[-2000:]
    return json.loads(child.stdout.strip().splitlines()[-1])


def _headless_env() -> dict[str, str]:
    drop = ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM", headless.LAZY_MARK)
    return {k: v for k, v in os.environ.items() if k not in drop}


def test_headless_import_loads_no_gl_and_children_inherit_the_lazy_choice() -> None:
    """Headless, ``import safe_sim_bridge`` leaves OpenGL unloaded (a training process never
    pays for it) and sets ``MUJOCO_GL=osmesa`` for later renderers; a child process that
    inherits that environment imports without GL too."""
    first = _probe(_headless_env())
    assert first == {"gl": "osmesa", "opengl": False, "mark": "osmesa"}
    inherited = {**_headless_env(), "MUJOCO_GL": "osmesa", "SAFE_SIM_BRIDGE_LAZY_GL": "osmesa"}
    assert _probe(inherited) == first


def test_a_users_backend_is_left_alone() -> None:
    """``MUJOCO_GL`` set by the user (no marker) is MuJoCo's to load at import, as always."""
    chosen = _probe({**_headless_env(), "MUJOCO_GL": "osmesa"})
    assert chosen == {"gl": "osmesa", "opengl": True, "mark": None}
