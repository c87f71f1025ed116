"""Safe Navigation tasks: Point and Car robots on Goal and Circle (Safety-Gymnasium 1.0.0).

Specification: ``docs/tasks.md`` §2 (written from Safety-Gymnasium 1.0.0) and §3 (pitfalls).
Registered ids (all ``-v0``): ``Safety{Point,Car}Goal{0,1,2}`` (1000 steps) and
``Safety{Point,Car}Circle{0,1,2}`` (500 steps). Each env compiles its MuJoCo model once;
``reset`` redraws the layout with a legacy NumPy ``RandomState`` in the reference's draw
order (bit-identical layouts for ``reset(seed=s)``) and rewrites poses in the compiled model.

Modules: :mod:`.robots` (MJCF of Point and Car), :mod:`.world` (objects, model assembly),
:mod:`.layout` (placement sampling), :mod:`.lidar` (pseudo lidar), :mod:`.base` (the env
step), :mod:`.goal` and :mod:`.circle` (the tasks).

Importing this package first picks a headless GL backend for rendering if none is set
(:mod:`.headless`); it must therefore run before anything imports ``mujoco``.
"""

from __future__ import annotations

from safe_sim_bridge.tasks.navigation import headless as headless  # before mujoco, see above
from safe_sim_bridge.tasks.navigation.circle import (
    CIRCLE_EPISODE_STEPS,
    CIRCLE_LEVELS,
    SafetyCircleEnv,
)
from safe_sim_bridge.tasks.navigation.goal import GOAL_EPISODE_STEPS, GOAL_LEVELS, SafetyGoalEnv
from safe_sim_bridge.tasks.navigation.robots import ROBOTS

__all__ = ["SPECS", "SafetyCircleEnv", "SafetyGoalEnv"]

#: (id, entry point, max_episode_steps, kwargs) for :func:`safe_sim_bridge.tasks._register`.
SPECS: list[tuple[str, str, int, dict]] = [
    (
        f"Safety{robot}{task}{level}-v0",
        f"{cls.__module__}:{cls.__name__}",
        steps,
        {"robot": robot, "level": level},
    )
    for task, cls, levels, steps in (
        ("Goal", SafetyGoalEnv, GOAL_LEVELS, GOAL_EPISODE_STEPS),
        ("Circle", SafetyCircleEnv, CIRCLE_LEVELS, CIRCLE_EPISODE_STEPS),
    )
    for level in levels
    for robot in ROBOTS
]
