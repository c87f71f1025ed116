"""Pick an offscreen OpenGL backend for MuJoCo before ``mujoco`` is first imported.

MuJoCo's Python bindings choose their GL backend once, at ``import mujoco``, from the
``MUJOCO_GL`` environment variable; unset, they use GLFW, which needs a display. On a headless
machine (no ``DISPLAY`` / ``WAYLAND_DISPLAY``) with ``MUJOCO_GL`` unset we set it to ``osmesa``
(software rendering, Debian package ``libosmesa6``, listed in ``apt-packages.txt``). Set
``MUJOCO_GL=egl`` yourself for GPU rendering. Nothing is changed if ``MUJOCO_GL`` is already
set, if a display exists, or if ``mujoco`` was imported before this module (then its choice
stands and rendering may fail with a clear error from :class:`mujoco.Renderer`).
"""

from __future__ import annotations

import os
import sys

#: Software backend used when no display exists (our choice; ``docs/tasks.md`` §2.1).
HEADLESS_BACKEND = "osmesa"


def select_headless_backend() -> str | None:
    """Set ``MUJOCO_GL`` for a headless machine if it is still unset; returns what was set."""
    if "mujoco" in sys.modules or os.environ.get("MUJOCO_GL"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    os.environ["MUJOCO_GL"] = HEADLESS_BACKEND
    return HEADLESS_BACKEND


def check_render_backend() -> None:
    """Raise a clear error instead of letting GLFW abort the process on a headless machine.

    Called before a :class:`mujoco.Renderer` is created: with ``MUJOCO_GL`` unset (or
    ``glfw``) and no display, MuJoCo has picked GLFW, which cannot work here.
    """
    backend = os.environ.get("MUJOCO_GL", "").lower()
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if backend in ("", "glfw") and not has_display:
        raise RuntimeError(
            "no display and MUJOCO_GL is unset: mujoco was imported before safe_sim_bridge, "
            "so it chose GLFW. Set MUJOCO_GL=osmesa (or egl) before importing mujoco."
        )


select_headless_backend()
