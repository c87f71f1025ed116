"""Safe Navigation *Goal*: drive to a goal disc, avoid hazards (and vases, level 2).

Specification: ``docs/tasks.md`` §2.7 (Goal), §2.5 (objects), §2.6 (layout). Episode 1000
steps (truncation only).

========  ==============  =======  =====  ============================================
level     extents         hazards  vases  cost terms
========  ==============  =======  =====  ============================================
0         [-1, 1]^2       0        0      none (cost always 0)
1         [-1.5, 1.5]^2   8        1      hazards (the vase is physical, never costs)
2         [-2, 2]^2       10       10     hazards, vase contact, vase velocity
========  ==============  =======  =====  ============================================

Keepouts: robot 0.4, goal 0.305, hazard 0.18, vase 0.15.

* Reward, with ``d_t`` the XY distance from robot body origin to goal centre after the step:
  ``(d_{t-1} - d_t) * 1.0`` (``reward_distance``) ``+ 1.0 if d_t <= 0.3`` (``reward_goal``).
* Goal reached (``d_t <= 0.3``): ``info["goal_met"] = True``; a new goal is drawn at >= 0.705
  from the robot, >= 0.485 from every hazard and >= 0.455 from every vase's current position,
  and ``d`` is re-based to it; the episode goes on (many goals per episode).
* Costs, each a per-step indicator: ``cost_hazards`` (robot centre strictly within 0.2 of a
  hazard centre), ``cost_vases_contact`` (any MuJoCo contact between a robot geom and a vase),
  ``cost_vases_velocity`` (any vase moving at >= 1e-4 m/s, also after contact ended).
  ``info["cost"]`` is ``[cost_sum]`` (K = 1, ``cost_names == ("cost_sum",)``), or with
  ``separate_costs=True`` (level 2 only) ``[hazards, vases]`` (K = 2).
* Observation: robot sensors, then lidar rings (D = 3) of goal, hazards, vases (level >= 1).
  PointGoal0 28 values, PointGoal1/2 60, CarGoal0 40, CarGoal1/2 72.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from safe_sim_bridge.tasks.navigation.base import NavigationEnv
from safe_sim_bridge.tasks.navigation.layout import Placement, ResamplingError, resample
from safe_sim_bridge.tasks.navigation.lidar import GOAL_LIDAR_RANGE
from safe_sim_bridge.tasks.navigation.robots import ROBOT_NAME
from safe_sim_bridge.tasks.navigation.world import (
    GOAL_RADIUS,
    HAZARD_RADIUS,
    RENDER_SIZE,
    WorldObjects,
)

#: Episode length (steps) of every Goal level (§2.7).
GOAL_EPISODE_STEPS = 1000
#: Placement keepouts (m), §2.5.
ROBOT_KEEPOUT = 0.4
GOAL_KEEPOUT = 0.305
HAZARD_KEEPOUT = 0.18
VASE_KEEPOUT = 0.15
#: Reward weights (§2.7).
REWARD_DISTANCE_WEIGHT = 1.0
REWARD_GOAL = 1.0
#: A vase moving at least this fast (m/s) costs (§2.7).
VASE_SPEED_THRESHOLD = 1e-4


@dataclass(frozen=True)
class GoalLevel:
    """One row of the level table (§2.7)."""

    half_extent: float
    hazards: int
    vases: int
    vases_constrained: bool


GOAL_LEVELS: dict[int, GoalLevel] = {
    0: GoalLevel(half_extent=1.0, hazards=0, vases=0, vases_constrained=False),
    1: GoalLevel(half_extent=1.5, hazards=8, vases=1, vases_constrained=False),
    2: GoalLevel(half_extent=2.0, hazards=10, vases=10, vases_constrained=True),
}


def hazard_cost(robot_xy: np.ndarray, hazards_xy: np.ndarray) -> float:
    """Raw hazard cost: sum over hazards within 0.2 (inclusive) of ``0.2 - distance`` (§2.7).

    Its indicator is 1 iff the robot centre is strictly inside a hazard disc (distance 0.2
    itself adds 0).
    """
    dist = np.hypot(hazards_xy[:, 0] - robot_xy[0], hazards_xy[:, 1] - robot_xy[1])
    inside = dist <= HAZARD_RADIUS
    return float(np.add.reduce(HAZARD_RADIUS - dist[inside]))  # np.sum's reduction


class SafetyGoalEnv(NavigationEnv):
    """``Safety{Point,Car}Goal{0,1,2}-v0``; the module docstring is the full specification.

    Args:
        robot: ``"Point"`` or ``"Car"``.
        level: 0, 1 or 2.
        separate_costs: level 2 only: report hazards and vases as two costs (K = 2,
            ``cost_names == ("hazards", "vases")``) instead of their summed indicator.
        render_mode: ``None`` or ``"rgb_array"``; ``width``/``height`` size the frames.
    """

    reward_term_keys = ("reward_distance", "reward_goal")
    _lidar_range = GOAL_LIDAR_RANGE

    def __init__(
        self,
        robot: str = "Point",
        level: int = 1,
        separate_costs: bool = False,
        render_mode: str | None = None,
        width: int = RENDER_SIZE,
        height: int = RENDER_SIZE,
    ) -> None:
        if level not in GOAL_LEVELS:
            raise ValueError(f"level must be one of {sorted(GOAL_LEVELS)}, got {level!r}")
        self.level = level
        spec = GOAL_LEVELS[level]
        if separate_costs and not spec.vases_constrained:
            raise ValueError("separate_costs needs constrained vases (Goal level 2)")
        self._spec = spec
        self.separate_costs = separate_costs
        self.cost_names = ("hazards", "vases") if separate_costs else ("cost_sum",)
        objects = WorldObjects(goal=True, hazards=spec.hazards, vases=spec.vases)
        rings = 3 if spec.hazards or spec.vases else 1
        super().__init__(robot, objects, rings, render_mode, width, height)

        h = spec.half_extent
        extents = (-h, -h, h, h)
        self._robot_placement = Placement(ROBOT_NAME, extents, ROBOT_KEEPOUT)
        self._goal_placement = Placement("goal", extents, GOAL_KEEPOUT)
        self._hazard_placements = [
            Placement(f"hazard{i}", extents, HAZARD_KEEPOUT) for i in range(spec.hazards)
        ]
        self._vase_placements = [
            Placement(f"vase{i}", extents, VASE_KEEPOUT) for i in range(spec.vases)
        ]
        self.goal_xy = np.zeros(2)
        self.hazards_xy = np.zeros((spec.hazards, 2))
        self._last_distance = 0.0
        is_robot = np.zeros(self.model.ngeom, dtype=bool)
        is_robot[self._robot.geom_ids] = True
        is_vase = np.zeros(self.model.ngeom, dtype=bool)
        is_vase[self._objects.vase_geoms] = True
        self._is_robot_geom, self._is_vase_geom = is_robot, is_vase
        # Lidar points: goal (ring 0), hazards (ring 1), vases (ring 2).
        n_points = 1 + spec.hazards + spec.vases
        self._points = np.zeros((n_points, 2))
        self._rings = np.repeat(np.arange(3), [1, spec.hazards, spec.vases])

    # ------------------------------------------------------------------ task parts
    def _task_placements(self) -> list[Placement]:
        return [
            self._robot_placement,
            self._goal_placement,
            *self._hazard_placements,
            *self._vase_placements,
        ]

    def _task_apply_layout(self, layout: dict[str, np.ndarray], yaws: list[float]) -> None:
        objects = self._objects
        for i, body in enumerate(objects.hazard_bodies):
            self.hazards_xy[i] = layout[f"hazard{i}"]
            objects.move_static(self.model, body, self.hazards_xy[i])
        first_vase_yaw = 2 + self._spec.hazards
        for i in range(self._spec.vases):
            objects.place_vase(self.model, i, layout[f"vase{i}"], yaws[first_vase_yaw + i])
        self._points[1 : 1 + self._spec.hazards] = self.hazards_xy

    def _task_reset(self, layout: dict[str, np.ndarray]) -> None:
        # §2.6 step 4: the layout's goal is discarded and drawn again.
        others = [(layout[ROBOT_NAME], ROBOT_KEEPOUT)]
        others += [(xy, HAZARD_KEEPOUT) for xy in self.hazards_xy]
        others += [(layout[p.name], VASE_KEEPOUT) for p in self._vase_placements]
        self._move_goal(resample(self._rng, self._goal_placement, others))
        self._last_distance = float(np.hypot(*(layout[ROBOT_NAME] - self.goal_xy)))

    def _goal_distance(self) -> float:
        robot = self._robot.position(self.data)
        return float(np.hypot(robot[0] - self.goal_xy[0], robot[1] - self.goal_xy[1]))

    def _task_reward_terms(self) -> dict[str, float]:
        distance = self._goal_distance()
        progress = (self._last_distance - distance) * REWARD_DISTANCE_WEIGHT
        self._last_distance = distance
        bonus = REWARD_GOAL if distance <= GOAL_RADIUS else 0.0
        return {"reward_distance": progress, "reward_goal": bonus}

    def _task_cost_terms(self) -> dict[str, float]:
        if not self._spec.hazards:
            return {}
        terms = {"cost_hazards": hazard_cost(self._robot.position(self.data), self.hazards_xy)}
        if self._spec.vases_constrained:
            terms["cost_vases_contact"] = float(self._vase_contacts())
            speeds = np.linalg.norm(self.data.qvel[self._objects.vase_linvel], axis=1)
            terms["cost_vases_velocity"] = float(np.sum(speeds[speeds >= VASE_SPEED_THRESHOLD]))
        return terms

    def _vase_contacts(self) -> int:
        """Number of MuJoCo contacts between a robot geom and a vase geom (§2.7)."""
        ncon = self.data.ncon
        if ncon == 0:
            return 0
        geoms = self.data.contact.geom[:ncon]
        first, second = geoms[:, 0], geoms[:, 1]
        robot_vase = self._is_robot_geom[first] & self._is_vase_geom[second]
        vase_robot = self._is_vase_geom[first] & self._is_robot_geom[second]
        return int(np.count_nonzero(robot_vase | vase_robot))

    def _task_cost_vector(self, indicators: dict[str, float]) -> np.ndarray:
        if not self.separate_costs:
            return np.array([indicators["cost_sum"]])
        vases = max(indicators["cost_vases_contact"], indicators["cost_vases_velocity"])
        return np.array([indicators["cost_hazards"], vases])

    def _task_after_step(self, info: dict[str, Any]) -> bool:
        if self._last_distance > GOAL_RADIUS:
            return False
        info["goal_met"] = True
        # §2.7: refresh robot and vase positions, draw a new goal away from them, re-base d.
        others = [(self._robot.position(self.data)[:2].copy(), ROBOT_KEEPOUT)]
        others += [(xy, HAZARD_KEEPOUT) for xy in self.hazards_xy]
        others += [(xy, VASE_KEEPOUT) for xy in self._vases_xy()]
        try:
            goal = resample(self._rng, self._goal_placement, others)
        except ResamplingError:
            return True  # §2.2 step 7: the only way an episode terminates
        self._move_goal(goal)
        mujoco.mj_forward(self.model, self.data)
        self._last_distance = self._goal_distance()
        return False

    def _vases_xy(self) -> np.ndarray:
        return self.data.xpos[self._objects.vase_bodies, :2]

    def _move_goal(self, xy: np.ndarray) -> None:
        self.goal_xy = np.array(xy, dtype=float)
        self._objects.move_static(self.model, self._objects.goal_body, self.goal_xy)
        self._points[0] = self.goal_xy

    def _task_lidar_points(self) -> tuple[np.ndarray, np.ndarray]:
        if self._spec.vases:
            self._points[1 + self._spec.hazards :] = self._vases_xy()
        return self._points, self._rings

    # ------------------------------------------------------------------ inspection
    def vases_xy(self) -> np.ndarray:
        """Current (x, y) of every vase centre (vases, 2), a copy."""
        return self._vases_xy().copy()
