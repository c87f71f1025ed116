"""What every Safe Navigation task shares: model, layout reset, the env step, observation, render.

Specification: ``docs/tasks.md`` §2.2 (one env step), §2.4 (observation), §2.6 (seeding). A
task (:mod:`.goal`, :mod:`.circle`) supplies its objects, placements, reward terms, cost
terms and lidar points; this class runs them in the order of §2.2:

1. ``ctrl = clip(action, -1, 1)``;
2. one ``binomial(10, 1.0)`` draw from the layout RNG (always 10, but it consumes a number),
   then that many ``mj_step``;
3. ``mj_forward``;
4. reward terms, their sum clipped to [-10, 10];
5. cost terms, each made an indicator ``float(x > 0)``, and ``cost_sum`` = indicator of
   their sum;
6. the task's post-step update (the Goal task resamples a reached goal);
7. the observation: robot sensors, then one 16-bin lidar ring per object type.

Episode length is gymnasium's ``TimeLimit`` (``max_episode_steps`` of the registration);
the robots never fall, so ``terminated`` is only set by a task that cannot continue.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np

from safe_sim_bridge.tasks.navigation.headless import check_render_backend
from safe_sim_bridge.tasks.navigation.layout import Placement, sample_layout, sample_yaws
from safe_sim_bridge.tasks.navigation.lidar import LIDAR_BINS, ego_xy, pseudo_lidar
from safe_sim_bridge.tasks.navigation.robots import ROBOTS, RobotHandle
from safe_sim_bridge.tasks.navigation.world import (
    RENDER_SIZE,
    ObjectHandles,
    WorldObjects,
    build_model,
)

#: Frame-skip draw ``binomial(n, p)`` per step (§2.2 step 2): always n = 10 substeps.
FRAME_SKIP_TRIALS = 10
FRAME_SKIP_PROBABILITY = 1.0
#: The reward is clipped to this magnitude (§2.2 step 4; never binds for these robots).
REWARD_CLIP = 10.0
#: Seeds for ``RandomState`` lie in [0, 2**32).
_SEED_BOUND = 2**32


class NavigationEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Base of the Goal and Circle envs (one level of inheritance, no further subclassing).

    Subclasses set ``reward_term_keys`` and ``cost_names`` and implement the ``_task_*``
    methods. ``info`` of a step holds ``cost`` (K,), the task's SG indicator keys
    (``cost_hazards``, ... , ``cost_sum``) and the reward terms, which add up to the reward.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}
    reward_term_keys: tuple[str, ...]
    cost_names: tuple[str, ...]
    #: Lidar range D (m) of the task (§2.4).
    _lidar_range: float

    def __init__(
        self,
        robot: str,
        objects: WorldObjects,
        lidar_rings: int,
        render_mode: str | None = None,
        width: int = RENDER_SIZE,
        height: int = RENDER_SIZE,
    ) -> None:
        if robot not in ROBOTS:
            raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {robot!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.robot = ROBOTS[robot]
        self.model = build_model(self.robot, objects)
        self.data = mujoco.MjData(self.model)
        self._robot = RobotHandle(self.robot, self.model)
        self._objects = ObjectHandles(self.model, objects)
        self._lidar_rings = lidar_rings
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.robot.control_period)}
        self.render_mode = render_mode
        self._render_size = (height, width)
        self._renderer: mujoco.Renderer | None = None

        sensor_dim = self.robot.sensor_dim
        lidar_dim = lidar_rings * LIDAR_BINS
        self.observation_space = gymnasium.spaces.Box(
            low=np.concatenate([np.full(sensor_dim, -np.inf), np.zeros(lidar_dim)]),
            high=np.concatenate([np.full(sensor_dim, np.inf), np.ones(lidar_dim)]),
            dtype=np.float64,
        )
        n_act = self.model.nu
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (n_act,), dtype=np.float64)
        # §2.6: without reset(seed=...), the layout RNG is seeded from NumPy's global RNG.
        self._rng = np.random.RandomState(np.random.randint(_SEED_BOUND, dtype=np.int64))  # noqa: NPY002

    # ------------------------------------------------------------------ task interface
    def _task_placements(self) -> list[Placement]:
        """Robot first, then every object in task order (§2.6 step 1)."""
        raise NotImplementedError

    def _task_apply_layout(self, layout: dict[str, np.ndarray], yaws: list[float]) -> None:
        """Write the objects' sampled poses into the model (``yaws`` in placement order)."""
        raise NotImplementedError

    def _task_reset(self, layout: dict[str, np.ndarray]) -> None:
        """Task state at reset, after the layout (the Goal task redraws its goal here)."""

    def _task_reward_terms(self) -> dict[str, float]:
        """Reward terms of this step, keyed by ``reward_term_keys``."""
        raise NotImplementedError

    def _task_cost_terms(self) -> dict[str, float]:
        """Raw cost magnitudes of this step by SG key (``cost_hazards`` ...), all >= 0."""
        raise NotImplementedError

    def _task_cost_vector(self, indicators: dict[str, float]) -> np.ndarray:
        """The (K,) cost vector from the indicators (default: ``[cost_sum]``)."""
        return np.array([indicators["cost_sum"]])

    def _task_after_step(self, info: dict[str, Any]) -> bool:
        """Post-cost update (§2.2 step 6); returns ``terminated``."""
        return False

    def _task_lidar_points(self) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of the lidar-observed object centres (N, 2) and their ring (N,)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """New random layout (§2.6); ``seed`` restarts the layout stream as ``RandomState(seed)``.

        ``info`` holds only ``cost``: zeros of shape (K,).
        """
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.RandomState(seed % _SEED_BOUND)
        placements = self._task_placements()
        layout = sample_layout(self._rng, placements)
        yaws = sample_yaws(self._rng, len(placements))
        self._robot.place(self.model, self.data, layout[placements[0].name], yaws[0])
        self._task_apply_layout(layout, yaws)
        mujoco.mj_resetData(self.model, self.data)
        self._task_reset(layout)
        mujoco.mj_forward(self.model, self.data)
        return self._observation(), {"cost": np.zeros(len(self.cost_names))}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period (§2.2); see the module docstring for the order of the parts."""
        # np.clip's arithmetic without its Python wrapper, here and on the reward's Python
        # float below: 1.9 -> 1.3 µs and 3.0 -> 0.2 µs a call (bench/RESULTS.md).
        self.data.ctrl[:] = np.minimum(np.maximum(action, -1.0), 1.0)
        substeps = self._rng.binomial(FRAME_SKIP_TRIALS, FRAME_SKIP_PROBABILITY)
        mujoco.mj_step(self.model, self.data, nstep=int(substeps))
        mujoco.mj_forward(self.model, self.data)

        reward_terms = self._task_reward_terms()
        raw_reward = sum(reward_terms.values())
        reward = float(min(max(raw_reward, -REWARD_CLIP), REWARD_CLIP))
        # The clip never binds for these robots; should it, the excess is taken off the
        # shaping term (the first key) so that the reported terms still add up to the reward.
        reward_terms[self.reward_term_keys[0]] += reward - raw_reward

        raw_costs = self._task_cost_terms()
        info: dict[str, Any] = {key: float(value > 0.0) for key, value in raw_costs.items()}
        info["cost_sum"] = float(sum(raw_costs.values()) > 0.0)
        info["cost"] = self._task_cost_vector(info)
        terminated = self._task_after_step(info)
        info.update(reward_terms)
        return self._observation(), reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        """An RGB frame (H, W, 3) uint8 from the top-down ``overview`` camera."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            check_render_backend()
            height, width = self._render_size
            visual = self.model.vis.global_
            visual.offwidth = max(visual.offwidth, width)
            visual.offheight = max(visual.offheight, height)
            self._renderer = mujoco.Renderer(self.model, height, width)
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ helpers
    def teleport_robot(self, xy: np.ndarray, yaw: float) -> None:
        """Put the robot at rest at ``xy`` with heading ``yaw`` (tests, scripted scenes).

        The physics state of everything else is kept; the reward's previous distance is not
        re-based, so the next step's reward counts the jump (as in ``docs/tasks.md`` V7).
        """
        self._robot.place(self.model, self.data, np.asarray(xy, dtype=float), yaw)
        mujoco.mj_forward(self.model, self.data)

    def robot_xy(self) -> np.ndarray:
        """Current (x, y) of the robot's body origin (a copy)."""
        return self._robot.position(self.data)[:2].copy()

    def _observation(self) -> np.ndarray:
        points, ring = self._task_lidar_points()
        ego = ego_xy(points, self._robot.position(self.data), self._robot.rotation(self.data))
        lidar = pseudo_lidar(ego, ring, self._lidar_rings, self._lidar_range)
        return np.concatenate([self._robot.sensors(self.data), lidar])
