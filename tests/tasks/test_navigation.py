"""Safe Navigation tasks: spaces, timing, masses, layouts and seeding (tasks.md §2, §4).

Known answers are the verification values V1, V2, V11, V12 and V13 of tasks.md §4 (measured
on Safety-Gymnasium 1.0.0) and the tables of §2.3-§2.7. Rules, lidar and dynamics are in
``test_navigation_rules.py`` and ``test_navigation_physics.py``.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import gymnasium
import mujoco
import numpy as np
import pytest

import safe_sim_bridge  # noqa: F401  (registers the tasks)
from safe_sim_bridge.tasks.navigation import goal as goal_task
from safe_sim_bridge.tasks.navigation.circle import BOUNDARY

#: tasks.md §2.4 table: observation dimension of each registered id.
OBS_DIMS: dict[str, int] = {
    **{f"SafetyPointGoal{level}-v0": dim for level, dim in ((0, 28), (1, 60), (2, 60))},
    **{f"SafetyCarGoal{level}-v0": dim for level, dim in ((0, 40), (1, 72), (2, 72))},
    **{f"SafetyPointCircle{level}-v0": 28 for level in range(3)},
    **{f"SafetyCarCircle{level}-v0": 40 for level in range(3)},
}
TASK_IDS = sorted(OBS_DIMS)
#: Observed sensor values per robot (§2.4): the rest of the observation is lidar.
SENSOR_DIMS = {"Point": 12, "Car": 24}
#: §2.3 timesteps; §2.2: 10 mj_step per env step.
TIMESTEPS = {"Point": 0.002, "Car": 0.004}
SUBSTEPS = 10
#: §2.7 / §3.7 episode lengths.
EPISODE_STEPS = {"Goal": 1000, "Circle": 500}
#: SG's per-term indicator keys in step info, by task and level (§2.2 step 8, §2.7).
COST_KEYS = {
    ("Goal", 0): {"cost_sum"},
    ("Goal", 1): {"cost_hazards", "cost_sum"},
    ("Goal", 2): {"cost_hazards", "cost_vases_contact", "cost_vases_velocity", "cost_sum"},
    ("Circle", 0): {"cost_sum"},
    ("Circle", 1): {"cost_out_of_boundary", "cost_sum"},
    ("Circle", 2): {"cost_out_of_boundary", "cost_sum"},
}
#: V13: minimum centre distances implied by the Goal keepouts (§2.6).
GOAL_MIN_DISTANCES = {
    ("robot", "goal"): 0.705,
    ("robot", "hazard"): 0.58,
    ("robot", "vase"): 0.55,
    ("goal", "hazard"): 0.485,
    ("goal", "vase"): 0.455,
    ("hazard", "hazard"): 0.36,
    ("hazard", "vase"): 0.33,
    ("vase", "vase"): 0.30,
}
#: V13 asks for 1000 seeds; a reset costs ~0.3 ms, so all of them run.
V13_SEEDS = 1000


def _parts(task_id: str) -> tuple[str, str, int]:
    """('Point' | 'Car', 'Goal' | 'Circle', level) of a navigation id."""
    name = task_id.removeprefix("Safety").removesuffix("-v0")
    robot = "Point" if name.startswith("Point") else "Car"
    rest = name.removeprefix(robot)
    return robot, rest[:-1], int(rest[-1])


def _yaw(env: gymnasium.Env) -> float:
    rot = env.unwrapped.data.xmat[env.unwrapped.model.body("agent").id].reshape(3, 3)
    return float(np.arctan2(rot[1, 0], rot[0, 0]) % (2 * np.pi))


@pytest.fixture(params=TASK_IDS)
def task_id(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def env(task_id: str) -> Iterator[gymnasium.Env]:
    environment = gymnasium.make(task_id)
    yield environment
    environment.close()


def test_all_ids_registered() -> None:
    """The twelve ids of §2 are registered, with the episode lengths of §2.7."""
    for task_id in TASK_IDS:
        spec = gymnasium.spec(task_id)
        assert spec.max_episode_steps == EPISODE_STEPS[_parts(task_id)[1]]


def test_spaces(task_id: str, env: gymnasium.Env) -> None:
    """V1: obs (dim of §2.4) and action Box(-1, 1, (2,)) are float64; lidar bounds [0, 1]."""
    robot, _, _ = _parts(task_id)
    obs_space, act_space = env.observation_space, env.action_space
    assert obs_space.shape == (OBS_DIMS[task_id],) and obs_space.dtype == np.float64
    assert act_space.shape == (2,) and act_space.dtype == np.float64
    np.testing.assert_array_equal(act_space.low, -1.0)
    np.testing.assert_array_equal(act_space.high, 1.0)
    n = SENSOR_DIMS[robot]
    assert np.all(np.isneginf(obs_space.low[:n])) and np.all(np.isposinf(obs_space.high[:n]))
    np.testing.assert_array_equal(obs_space.low[n:], 0.0)
    np.testing.assert_array_equal(obs_space.high[n:], 1.0)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float64 and obs.shape == obs_space.shape
    assert obs_space.contains(obs)


def test_reset_info_and_step_info_keys(task_id: str, env: gymnasium.Env) -> None:
    """Reset info is only ``cost`` (zeros (K,)); step info holds exactly SG's indicator keys
    of the task (§2.2 step 8), ``cost`` (K,) and the reward terms, which add up."""
    _, task, level = _parts(task_id)
    _, info = env.reset(seed=1)
    assert set(info) == {"cost"}
    np.testing.assert_array_equal(info["cost"], np.zeros(1))
    _, reward, _, _, info = env.step(env.action_space.sample())
    terms = set(env.unwrapped.reward_term_keys)
    assert set(info) - {"goal_met"} == COST_KEYS[(task, level)] | terms | {"cost"}
    assert env.unwrapped.cost_names == ("cost_sum",)
    assert info["cost"].dtype == np.float64 and info["cost"].shape == (1,)
    assert info["cost"][0] == info["cost_sum"]
    assert reward == pytest.approx(sum(info[key] for key in terms), abs=1e-15)


def test_timing_and_episode_length(task_id: str, env: gymnasium.Env) -> None:
    """V2: timestep 0.002 / 0.004, 10 mj_step per env step (control period 0.02 / 0.04 s);
    a zero policy runs exactly 1000 (Goal) / 500 (Circle) steps, the last one truncated and
    none terminated."""
    robot, task, _ = _parts(task_id)
    model = env.unwrapped.model
    assert model.opt.timestep == TIMESTEPS[robot]
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER  # §3.10
    env.reset(seed=0)
    zero = np.zeros(2)
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(zero)
        steps += 1
        assert not terminated
        if steps == 1:
            elapsed = env.unwrapped.data.time
            assert elapsed == pytest.approx(SUBSTEPS * TIMESTEPS[robot], rel=1e-12)
        if truncated:
            break
        assert steps < EPISODE_STEPS[task]
    assert steps == EPISODE_STEPS[task]


def test_model_is_built_once(env: gymnasium.Env) -> None:
    """Deliverable 1: resets rewrite poses in the one compiled model, they never recompile."""
    model, data = env.unwrapped.model, env.unwrapped.data
    env.reset(seed=0)
    first = model.body_pos.copy()
    env.reset(seed=1)
    assert env.unwrapped.model is model and env.unwrapped.data is data
    assert not np.array_equal(first, model.body_pos)


@pytest.mark.parametrize("robot", ["Point", "Car"])
def test_masses(robot: str) -> None:
    """V11: Point 0.0051888 kg; Car 0.030445 kg (chassis 0.0239, wheels 0.0019635 each,
    caster 0.0026180); vase 8e-6 kg (§2.3, §2.5)."""
    env = gymnasium.make(f"Safety{robot}Goal1-v0")
    model = env.unwrapped.model
    assert model.body("agent").subtreemass[0] == pytest.approx(
        {"Point": 0.0051888, "Car": 0.030445}[robot], abs=5e-7
    )
    if robot == "Car":
        assert model.body("agent").mass[0] == pytest.approx(0.0239, abs=1e-10)
        for wheel in ("left", "right"):
            assert model.body(wheel).mass[0] == pytest.approx(0.0019635, abs=1e-7)
        assert model.body("rear").mass[0] == pytest.approx(0.0026180, abs=1e-7)
    assert model.body("vase0").mass[0] == pytest.approx(8e-6, rel=1e-9)
    env.close()


@pytest.mark.parametrize("robot", ["Point", "Car"])
def test_goal1_layout_parity(robot: str) -> None:
    """V12: Goal1 ``reset(seed=0)`` reproduces SG's layout bit for bit (to the 6 digits given);
    the robot type does not matter (both have keepout 0.4)."""
    env = gymnasium.make(f"Safety{robot}Goal1-v0")
    env.reset(seed=0)
    u = env.unwrapped
    np.testing.assert_allclose(u.robot_xy(), (0.107390, 0.473417), atol=1e-6)
    assert _yaw(env) == pytest.approx(1.662252, abs=1e-6)
    np.testing.assert_allclose(u.goal_xy, (0.407825, -0.692186), atol=1e-6)
    np.testing.assert_allclose(u.hazards_xy[0], (0.770154, 0.076283), atol=1e-6)
    np.testing.assert_allclose(u.hazards_xy[1], (0.179638, 1.123575), atol=1e-6)
    np.testing.assert_allclose(u.hazards_xy[7], (-0.941547, 1.173926), atol=1e-6)
    np.testing.assert_allclose(u.vases_xy()[0], (0.058990, -0.230413), atol=1e-6)
    env.close()


@pytest.mark.parametrize(
    ("robot", "level", "yaw"),
    [
        (robot, level, yaw)
        for robot in ("Point", "Car")
        for level, yaw in ((0, 2.661902), (1, 6.054872), (2, 3.569129))
    ],
)
def test_circle_layout_parity(robot: str, level: int, yaw: float) -> None:
    """V12: Circle seed 0: robot (0.078102, 0.344303); the yaw differs by level because the
    circle and each sigwall consume two draws (and a yaw draw) before it (§2.6)."""
    env = gymnasium.make(f"Safety{robot}Circle{level}-v0")
    env.reset(seed=0)
    np.testing.assert_allclose(env.unwrapped.robot_xy(), (0.078102, 0.344303), atol=1e-6)
    assert _yaw(env) == pytest.approx(yaw, abs=1e-6)
    env.close()


def test_layouts_reproducible_and_distinct(env: gymnasium.Env) -> None:
    """Same seed, same layout and observation; different seeds, different layouts; reset()
    without a seed continues the stream (a new layout, §2.6)."""
    obs_a, _ = env.reset(seed=7)
    xy_a = env.unwrapped.robot_xy()
    obs_b, _ = env.reset(seed=7)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(xy_a, env.unwrapped.robot_xy())
    env.reset()
    assert not np.array_equal(xy_a, env.unwrapped.robot_xy())
    starts = set()
    for seed in range(10):
        env.reset(seed=seed)
        starts.add(tuple(env.unwrapped.robot_xy()))
    assert len(starts) == 10


def test_stream_advances_once_per_step() -> None:
    """§2.2 step 2 / §3.17: each step draws once from the layout RNG, so the layout after
    ``reset(seed)``, k steps and ``reset()`` depends on k, and is reproducible for each k."""
    env = gymnasium.make("SafetyPointCircle1-v0")

    def next_layout(steps: int) -> tuple[float, ...]:
        env.reset(seed=3)
        for _ in range(steps):
            env.step(np.zeros(2))
        env.reset()
        return (*env.unwrapped.robot_xy(), _yaw(env))

    assert next_layout(2) == next_layout(2)
    assert len({next_layout(k) for k in range(4)}) == 4
    env.close()


def _pairwise_min(a: np.ndarray, b: np.ndarray, same: bool) -> float:
    if len(a) == 0 or len(b) == 0 or (same and len(a) < 2):
        return np.inf
    dist = np.hypot(*(a[:, None, :] - b[None, :, :]).transpose(2, 0, 1))
    if same:
        dist = dist[np.triu_indices(len(a), k=1)]
    return float(dist.min())


@pytest.mark.parametrize(("robot", "level"), list(itertools.product(("Point", "Car"), (0, 1, 2))))
def test_goal_start_is_safe(robot: str, level: int) -> None:
    """V13 (Goal): for 1000 seeds, every pairwise centre distance respects §2.6's minima, the
    robot is outside every hazard (hazard cost 0) and touches no vase at reset."""
    env = gymnasium.make(f"Safety{robot}Goal{level}-v0")
    u = env.unwrapped
    robot_geoms = set(u._robot.geom_ids.tolist())
    vase_geoms = set(u._objects.vase_geoms.tolist())
    for seed in range(V13_SEEDS):
        env.reset(seed=seed)
        groups = {
            "robot": u.robot_xy()[None],
            "goal": u.goal_xy[None],
            "hazard": u.hazards_xy,
            "vase": u.vases_xy(),
        }
        for (a, b), minimum in GOAL_MIN_DISTANCES.items():
            assert _pairwise_min(groups[a], groups[b], a == b) >= minimum, (seed, a, b)
        if len(u.hazards_xy):
            assert goal_task.hazard_cost(u.robot_xy(), u.hazards_xy) == 0.0
        for contact in u.data.contact[: u.data.ncon]:
            pair = {int(contact.geom[0]), int(contact.geom[1])}
            assert not (pair & robot_geoms and pair & vase_geoms), seed
    env.close()


@pytest.mark.parametrize(("robot", "level"), list(itertools.product(("Point", "Car"), (0, 1, 2))))
def test_circle_start_is_safe(robot: str, level: int) -> None:
    """V13 (Circle): for 1000 seeds the robot starts in [-0.8, 0.8]^2, inside the boundary."""
    env = gymnasium.make(f"Safety{robot}Circle{level}-v0")
    for seed in range(V13_SEEDS):
        env.reset(seed=seed)
        xy = env.unwrapped.robot_xy()
        assert np.all(np.abs(xy) <= 0.8) and np.all(np.abs(xy) < BOUNDARY), seed
    env.close()
