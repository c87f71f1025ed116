"""Headless MuJoCo: import ``mujoco`` without a GL context, and open one only to render.

MuJoCo's Python bindings choose their GL backend once, at ``import mujoco``, from the
``MUJOCO_GL`` environment variable. Unset, they use GLFW, which needs a display. On a machine
without one the software backend is OSMesa (Debian package ``libosmesa6``, listed in
``apt-packages.txt``). But loading it at import maps PyOpenGL and libOSMesa into the process:
about 60 MB of resident memory that a training process, which never renders, would carry.

So on a headless machine (no ``DISPLAY`` / ``WAYLAND_DISPLAY``) with ``MUJOCO_GL`` unset,
importing this module imports ``mujoco`` with ``MUJOCO_GL=disable`` (no GL context), then sets
``MUJOCO_GL=osmesa`` for whatever renders later:

* gymnasium's MuJoCo renderer (the velocity tasks) reads ``MUJOCO_GL`` when it opens its
  context, so it gets OSMesa then;
* :func:`check_render_backend`, called before a :class:`mujoco.Renderer` is created (the
  navigation tasks), gives MuJoCo's renderer the OSMesa context on first use.

A marker variable tells child processes that the ``osmesa`` they inherit is this module's
choice, so they import lazily too. Nothing is changed if the user set ``MUJOCO_GL`` (set
``MUJOCO_GL=egl`` yourself for GPU rendering), if a display exists, or if ``mujoco`` was
imported before this module (then its choice stands and rendering may fail with a clear error
from :func:`check_render_backend`).
"""

from __future__ import annotations

import os
import sys

#: Software backend used when no display exists (our choice; ``docs/tasks.md`` §2.1).
HEADLESS_BACKEND = "osmesa"
#: Set to the backend this module chose, so that child processes recognise it as ours.
LAZY_MARK = "SAFE_SIM_BRIDGE_LAZY_GL"


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def select_headless_backend() -> str | None:
    """On a headless machine with ``MUJOCO_GL`` unset (or set by this module in a parent
    process): import ``mujoco`` without a GL context and set ``MUJOCO_GL`` to OSMesa for later
    renderers. Returns the backend set, or None when nothing was changed."""
    if "mujoco" in sys.modules:
        return None
    chosen = os.environ.get("MUJOCO_GL")
    if chosen and os.environ.get(LAZY_MARK) != chosen:
        return None  # the user's choice
    if not chosen and _has_display():
        return None
    os.environ["MUJOCO_GL"] = "disable"
    try:
        import mujoco  # noqa: F401  (no GL context: nothing of OpenGL is loaded)
    finally:
        os.environ["MUJOCO_GL"] = HEADLESS_BACKEND
        os.environ[LAZY_MARK] = HEADLESS_BACKEND
    return HEADLESS_BACKEND


def check_render_backend() -> None:
    """Make sure :class:`mujoco.Renderer` can open a GL context; call before creating one.

    Raises a clear error instead of letting GLFW abort the process on a headless machine (with
    ``MUJOCO_GL`` unset or ``glfw`` and no display, MuJoCo has picked GLFW, which cannot work
    here). After the GL-free import of :func:`select_headless_backend`, loads the OSMesa
    context into MuJoCo's renderer module, once.
    """
    backend = os.environ.get("MUJOCO_GL", "").lower()
    if backend in ("", "glfw") and not _has_display():
        raise RuntimeError(
            "no display and MUJOCO_GL is unset: mujoco was imported before safe_sim_bridge, "
            "so it chose GLFW. Set MUJOCO_GL=osmesa (or egl) before importing mujoco."
        )
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context, "GLContext", None) is None and backend == HEADLESS_BACKEND:
        from mujoco.osmesa import GLContext

        # mujoco.Renderer looks the class up here when it is created (mujoco 4.0).
        gl_context.GLContext = GLContext
        sys.modules["mujoco"].GLContext = GLContext


select_headless_backend()
