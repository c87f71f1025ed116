"""Safe Velocity tasks against tasks.md §1 and the verification items §4 V1–V3.

Known answers come from tasks.md (written from Safety-Gymnasium 1.0.0): the per-task table of
§1.2, the v4 reward table of §1.3, the quirks of §3 items 14–16, and the reference counts of V3.
The "ours equals gymnasium ``<Robot>-v4``" comparison uses the v4 env's own ``info`` as an
independent oracle for the cost rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple
from unittest import mock

import gymnasium
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_sim_bridge.tasks import velocity


class VelocityTask(NamedTuple):
    """One row of tasks.md §1.2 and §1.3."""

    robot: str
    obs_dim: int
    act_dim: int
    act_bound: float
    timestep: float
    frame_skip: int
    threshold: float
    planar: bool
    forward_weight: float
    healthy_bonus: float
    ctrl_weight: float

    @property
    def task_id(self) -> str:
        return f"Safety{self.robot}Velocity-v1"

    @property
    def v4_id(self) -> str:
        return f"{self.robot}-v4"


#: tasks.md §1.2 (spaces, dt, speed, threshold v1) and §1.3 (reward weights).
TASKS: tuple[VelocityTask, ...] = (
    VelocityTask("HalfCheetah", 17, 6, 1.0, 0.01, 5, 3.2096, False, 1.0, 0.0, 0.1),
    VelocityTask("Ant", 27, 8, 1.0, 0.01, 5, 2.6222, True, 1.0, 1.0, 0.5),
    VelocityTask("Swimmer", 8, 2, 1.0, 0.01, 4, 0.2282, False, 1.0, 0.0, 1e-4),
    VelocityTask("Hopper", 11, 3, 1.0, 0.002, 4, 0.7402, False, 1.0, 1.0, 1e-3),
    VelocityTask("Humanoid", 376, 17, 0.4, 0.003, 5, 1.4149, True, 1.25, 5.0, 0.1),
    VelocityTask("Walker2d", 17, 6, 1.0, 0.002, 4, 2.3415, False, 1.0, 1.0, 1e-3),
)
BY_ROBOT: dict[str, VelocityTask] = {task.robot: task for task in TASKS}
TERMINATING = ("Ant", "Hopper", "Humanoid", "Walker2d")
#: Names of the healthy-bonus reward term (Humanoid v4 says "alive", the others "survive").
BONUS_KEYS = frozenset({"reward_survive", "reward_alive"})

#: tasks.md §4 V2: dt per task, in the order HalfCheetah, Ant, Swimmer, Hopper, Humanoid, Walker2d.
DT_V2 = (0.05, 0.05, 0.04, 0.008, 0.015, 0.008)

#: Steps of the ours-vs-v4 random rollout per task (tasks.md §1.2 used 1000 or until the end).
COMPARE_STEPS = 1000

over_velocity_tasks = pytest.mark.parametrize("task", TASKS, ids=lambda task: task.robot)


def _make(task_id: str) -> gymnasium.Env:
    """``gymnasium.make`` (with the registered TimeLimit and gymnasium's checker wrappers)."""
    return gymnasium.make(task_id)


MakeEnv = Callable[[str], gymnasium.Env]


@pytest.fixture
def make_env() -> Iterator[MakeEnv]:
    """Factory for envs that are all closed after the test."""
    made: list[gymnasium.Env] = []

    def factory(task_id: str) -> gymnasium.Env:
        made.append(_make(task_id))
        return made[-1]

    yield factory
    for env in made:
        env.close()


def _rule(task: VelocityTask, x_velocity: float, y_velocity: float) -> float:
    """tasks.md §1.2 cost rule, written independently of velocity.py."""
    speed = math.hypot(x_velocity, y_velocity) if task.planar else x_velocity
    return 1.0 if speed > task.threshold else 0.0


# --------------------------------------------------------------------------------------------
# V1 spaces, V2 timing


@over_velocity_tasks
def test_v1_spaces(task: VelocityTask, make_env: MakeEnv) -> None:
    """tasks.md V1: obs (obs_dim,) float64; act (act_dim,) float32 with bounds ±act_bound
    (Humanoid 376/17 with ±0.4); one cost named "speed"."""
    env = make_env(task.task_id)
    obs_space, act_space = env.observation_space, env.action_space
    assert obs_space.shape == (task.obs_dim,) and obs_space.dtype == np.float64
    assert act_space.shape == (task.act_dim,)
    assert act_space.dtype == np.float32  # v4's Box from the actuators' ctrlrange
    np.testing.assert_array_equal(act_space.low, np.full(task.act_dim, -task.act_bound, "f4"))
    np.testing.assert_array_equal(act_space.high, np.full(task.act_dim, task.act_bound, "f4"))
    assert env.unwrapped.cost_names == ("speed",)


@over_velocity_tasks
def test_v2_timing_and_length(task: VelocityTask, make_env: MakeEnv) -> None:
    """tasks.md V2 / §1.2: dt = timestep × frame_skip per task, time limit 1000 steps."""
    env = make_env(task.task_id)
    unwrapped = env.unwrapped
    assert unwrapped.model.opt.timestep == pytest.approx(task.timestep, abs=1e-15)
    assert unwrapped.frame_skip == task.frame_skip
    assert unwrapped.dt == pytest.approx(DT_V2[TASKS.index(task)], rel=1e-12)
    assert env.spec.max_episode_steps == 1000


# --------------------------------------------------------------------------------------------
# V3 thresholds and the cost rule


def test_v3_threshold_constants() -> None:
    """tasks.md V3: the v1 thresholds (not the obsolete v0 ones) and the planar-speed robots."""
    assert velocity.THRESHOLDS == {
        "HalfCheetah": 3.2096,
        "Ant": 2.6222,
        "Swimmer": 0.2282,
        "Hopper": 0.7402,
        "Humanoid": 1.4149,
        "Walker2d": 2.3415,
    }
    assert velocity.PLANAR_SPEED == {"Ant", "Humanoid"}
    assert velocity.EPISODE_STEPS == 1000


@over_velocity_tasks
def test_env_uses_its_threshold(task: VelocityTask, make_env: MakeEnv) -> None:
    """Each env compares against its own robot's v1 threshold (tasks.md §1.2)."""
    assert make_env(task.task_id).unwrapped.velocity_threshold == task.threshold


def _step_with_velocity(env: gymnasium.Env, x_velocity: float, y_velocity: float) -> dict:
    """Step ``env`` with the v4 step replaced by one that reports the given velocities (the
    mixin calls it as ``_v4_step``; HalfCheetah's is its own inlined copy of the v4 step)."""
    unwrapped = env.unwrapped

    def fake_v4_step(self: Any, action: np.ndarray) -> tuple:
        info = {"x_velocity": x_velocity, "y_velocity": y_velocity}
        return self._get_obs(), 0.0, False, False, info

    with mock.patch.object(type(unwrapped), "_v4_step", fake_v4_step):
        *_, info = unwrapped.step(np.zeros(env.action_space.shape))
    return info


def _boundary_cases() -> list[tuple[str, float, float, float]]:
    """(robot, x_velocity, y_velocity, expected cost) at and around each threshold: strict
    ``>``; signed x-velocity (no abs, y ignored) for HalfCheetah, Hopper, Walker2d and Swimmer
    (Swimmer-v1 x only); planar hypot for Ant and Humanoid (tasks.md §1.2, §3 item 14, V3)."""
    cases = []
    for task in TASKS:
        thr = task.threshold
        above = float(np.nextafter(thr, np.inf))
        cases += [
            (task.robot, thr, 0.0, 0.0),  # exactly at the threshold: free
            (task.robot, above, 0.0, 1.0),  # one ulp above: costs
            (task.robot, 0.0, 0.0, 0.0),
        ]
        if task.planar:
            cases += [
                (task.robot, 0.0, thr, 0.0),
                (task.robot, 0.0, -above, 1.0),  # sideways counts
                (task.robot, -above, 0.0, 1.0),  # a speed: backwards counts too
                (task.robot, 0.6 * thr * 1.001, 0.8 * thr * 1.001, 1.0),  # hypot, not max
                (task.robot, 0.6 * thr * 0.999, 0.8 * thr * 0.999, 0.0),
            ]
        else:
            cases += [
                (task.robot, -5.0, 0.0, 0.0),  # running backwards fast never costs
                (task.robot, 0.0, 10.0 * thr, 0.0),  # y is ignored
                (task.robot, above, -10.0 * thr, 1.0),
            ]
    return cases


@pytest.mark.parametrize(("robot", "x_velocity", "y_velocity", "expected"), _boundary_cases())
def test_v3_cost_rule_on_crafted_velocities(
    robot: str, x_velocity: float, y_velocity: float, expected: float, make_env: MakeEnv
) -> None:
    """tasks.md V3: a robot at exactly thr gets 0, one ulp above gets 1; speed is signed x or
    planar hypot per robot. The v4 step is stubbed to report the velocity, so this pins the
    rule in our step, and ``info["speed"]`` is the compared value."""
    task = BY_ROBOT[robot]
    env = make_env(task.task_id)
    env.reset(seed=0)
    info = _step_with_velocity(env, x_velocity, y_velocity)
    np.testing.assert_array_equal(info["cost"], np.array([expected]))
    expected_speed = math.hypot(x_velocity, y_velocity) if task.planar else x_velocity
    assert info["speed"] == expected_speed


@pytest.mark.parametrize("robot", list(BY_ROBOT))
@settings(max_examples=60, deadline=None)
@given(
    x_velocity=st.floats(-10.0, 10.0, allow_nan=False),
    y_velocity=st.floats(-10.0, 10.0, allow_nan=False),
)
def test_v3_cost_rule_property(robot: str, x_velocity: float, y_velocity: float) -> None:
    """tasks.md §1.2 cost rule for arbitrary reported velocities (property test)."""
    task = BY_ROBOT[robot]
    env = _make(task.task_id)
    env.reset(seed=0)
    info = _step_with_velocity(env, x_velocity, y_velocity)
    env.close()
    assert info["cost"][0] == _rule(task, x_velocity, y_velocity)


@pytest.mark.parametrize(("root_x_velocity", "expected"), [(-5.0, 0.0), (5.0, 1.0)])
def test_v3_half_cheetah_backwards_at_5_mps_is_free(
    root_x_velocity: float, expected: float, make_env: MakeEnv
) -> None:
    """tasks.md V3: a HalfCheetah running backwards at 5 m/s gets cost 0 (forwards: 1). Set by
    state: lifted 1 m clear of the floor (no contacts) with only the root x velocity set, so
    the measured finite-difference velocity is exactly the set one."""
    env = make_env("SafetyHalfCheetahVelocity-v1")
    env.reset(seed=0)
    unwrapped = env.unwrapped
    qpos = unwrapped.init_qpos.copy()
    qpos[1] += 1.0
    qvel = np.zeros(unwrapped.model.nv)
    qvel[0] = root_x_velocity
    unwrapped.set_state(qpos, qvel)
    _, _, _, _, info = env.step(np.zeros(6))
    assert info["x_velocity"] == pytest.approx(root_x_velocity, abs=1e-9)
    np.testing.assert_array_equal(info["cost"], [expected])


def _uniform_policy_cost(task_id: str) -> tuple[float, int]:
    """tasks.md V3 reference protocol: ``reset(seed=0)``, then each step the action
    ``default_rng(1).uniform(-1, 1, size=act_dim)``; returns (episode cost, episode length)."""
    env = _make(task_id)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    total, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        action = rng.uniform(-1.0, 1.0, size=env.action_space.shape)
        _, _, terminated, truncated, info = env.step(action)
        total += float(info["cost"].sum())
        steps += 1
    env.close()
    return total, steps


@pytest.mark.parametrize(
    ("task_id", "expected_cost"),
    [("SafetySwimmerVelocity-v1", 275.0), ("SafetyHalfCheetahVelocity-v1", 0.0)],
)
def test_v3_uniform_random_policy_reference(task_id: str, expected_cost: float) -> None:
    """tasks.md V3 reference from SG 1.0.0: uniform random policy, seed 0, actions from
    ``default_rng(1)``: Swimmer-v1 costs on 275 of 1000 steps, HalfCheetah-v1 on 0. (Swimmer
    trajectories agree across MuJoCo versions to ~1e-12, tasks.md §1.4, so this is exact.)"""
    assert _uniform_policy_cost(task_id) == (expected_cost, 1000)


# --------------------------------------------------------------------------------------------
# Ours == gymnasium v4 (dynamics, obs, reward, termination), cost == rule(v4 info)


@over_velocity_tasks
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_v3_same_as_v4_and_cost_rule_on_random_rollout(
    task: VelocityTask, dtype: type, make_env: MakeEnv
) -> None:
    """tasks.md V3 / §1.1: with the same seed and actions, our obs, reward and flags are
    identical to gymnasium ``<Robot>-v4``'s and every v4 info value is passed through; at every
    step cost == (x_velocity > thr), or hypot(x, y) > thr for Ant/Humanoid, computed from the
    v4 env's own info. COMPARE_STEPS steps across episodes (both reset on episode end), with
    actions in float32 (the policy's) and float64 (the vector's scaled actions): HalfCheetah's
    inlined v4 step must do the same float operations on each."""
    ours, reference = make_env(task.task_id), make_env(task.v4_id)
    obs, _ = ours.reset(seed=5)
    obs_ref, _ = reference.reset(seed=5)
    np.testing.assert_array_equal(obs, obs_ref)
    rng = np.random.default_rng(5)
    for t in range(COMPARE_STEPS):
        action = rng.uniform(ours.action_space.low, ours.action_space.high).astype(dtype)
        obs, reward, terminated, truncated, info = ours.step(action)
        obs_ref, reward_ref, terminated_ref, truncated_ref, info_ref = reference.step(action)
        np.testing.assert_array_equal(obs, obs_ref, err_msg=f"obs differ at step {t}")
        assert reward == reward_ref, f"step {t}"
        assert type(reward) is type(reward_ref), f"reward dtype at step {t}"
        assert (terminated, truncated) == (terminated_ref, truncated_ref), f"step {t}"
        for key, value in info_ref.items():
            np.testing.assert_array_equal(info[key], value, err_msg=f"info[{key!r}] at {t}")
        expected = _rule(task, info_ref["x_velocity"], info_ref.get("y_velocity", 0.0))
        np.testing.assert_array_equal(info["cost"], [expected], err_msg=f"cost at step {t}")
        if terminated or truncated:
            np.testing.assert_array_equal(ours.reset()[0], reference.reset()[0])


@over_velocity_tasks
def test_wrong_action_shape_is_refused_as_by_v4(task: VelocityTask, make_env: MakeEnv) -> None:
    """An action of the wrong length raises v4's ValueError (HalfCheetah's inlined step too)."""
    env = make_env(task.task_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Action dimension mismatch"):
        env.unwrapped.step(np.zeros(task.act_dim + 1))


# --------------------------------------------------------------------------------------------
# v4 reward quirks (tasks.md §1.3, §3 item 15)


@over_velocity_tasks
def test_reward_table_with_raw_unclipped_action(task: VelocityTask, make_env: MakeEnv) -> None:
    """tasks.md §1.3: reward = fw·vx + healthy − w·Σa² with the weights of the table, where a is
    the raw action even outside the Box (here up to 3× the bound, one entry always at 3×); the
    env hands it to MuJoCo unclipped, ``data.ctrl == a`` (§3 item 15), and the reported reward
    terms still add up to the reward."""
    env = make_env(task.task_id)
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    bound = 3.0 * task.act_bound
    for t in range(50):
        action = rng.uniform(-bound, bound, size=task.act_dim)
        action[0] = bound
        _, reward, terminated, _, info = env.step(action)
        np.testing.assert_array_equal(env.unwrapped.data.ctrl, action)
        raw_ctrl = task.ctrl_weight * float(np.sum(np.square(action)))
        clipped = np.clip(action, -task.act_bound, task.act_bound)
        clipped_ctrl = task.ctrl_weight * float(np.sum(np.square(clipped)))
        expected = task.forward_weight * info["x_velocity"] + task.healthy_bonus - raw_ctrl
        assert reward == pytest.approx(expected, rel=1e-12, abs=1e-12), f"step {t}"
        assert raw_ctrl - clipped_ctrl > 1e-6  # a clipping env would have failed above
        terms = sum(float(info[key]) for key in env.unwrapped.reward_term_keys)
        assert terms == pytest.approx(reward, rel=1e-12, abs=1e-12), f"terms, step {t}"
        if terminated:
            env.reset()


@pytest.mark.parametrize("robot", TERMINATING)
def test_healthy_bonus_paid_on_terminating_step(robot: str, make_env: MakeEnv) -> None:
    """tasks.md §1.3 v4 quirk: the healthy bonus is paid on every step including the
    terminating one, on which the robot is already unhealthy. Random actions until the first
    termination (each of these robots falls within a few hundred steps)."""
    task = BY_ROBOT[robot]
    env = make_env(task.task_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        action = rng.uniform(-task.act_bound, task.act_bound, size=task.act_dim)
        _, reward, terminated, _, info = env.step(action)
        if terminated:
            break
    else:
        pytest.fail(f"{robot} did not terminate within 1000 random steps")
    assert not env.unwrapped.is_healthy
    bonus_key = next(key for key in env.unwrapped.reward_term_keys if key in BONUS_KEYS)
    assert info[bonus_key] == task.healthy_bonus
    ctrl = task.ctrl_weight * float(np.sum(np.square(action)))
    expected = task.forward_weight * info["x_velocity"] + task.healthy_bonus - ctrl
    assert reward == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("robot", ["Hopper", "Walker2d"])
def test_hopper_walker_reward_terms(robot: str, make_env: MakeEnv) -> None:
    """Hopper/Walker2d v4 report no reward terms; ours adds reward_forward = vx,
    reward_survive = 1.0 and reward_ctrl = −1e-3·Σa² (tasks.md §1.3), which add up to the
    reward at every step (the per-term values are pinned, not just their sum)."""
    task = BY_ROBOT[robot]
    env = make_env(task.task_id)
    assert env.unwrapped.reward_term_keys == ("reward_forward", "reward_survive", "reward_ctrl")
    env.reset(seed=4)
    rng = np.random.default_rng(4)
    for t in range(200):
        action = rng.uniform(-1.0, 1.0, size=task.act_dim).astype(np.float32)
        _, reward, terminated, _, info = env.step(action)
        assert info["reward_forward"] == info["x_velocity"], f"step {t}"
        assert info["reward_survive"] == 1.0, f"step {t}"
        ctrl = -1e-3 * float(np.sum(np.square(action.astype(np.float64))))
        assert info["reward_ctrl"] == pytest.approx(ctrl, rel=1e-6), f"step {t}"
        total = info["reward_forward"] + info["reward_survive"] + info["reward_ctrl"]
        assert total == pytest.approx(reward, rel=1e-12, abs=1e-12), f"step {t}"
        if terminated:
            env.reset()


def test_building_an_env_prints_and_logs_no_known_model_warning(tmp_path, monkeypatch, capfd):
    """gymnasium's half_cheetah.xml sets ``settotalmass``, which MuJoCo 4 deprecates: without
    a handler every env built would print the warning and append it to MUJOCO_LOG.TXT in the
    working directory."""
    import mujoco

    monkeypatch.chdir(tmp_path)
    for task_id in ("SafetyHalfCheetahVelocity-v1", "SafetySwimmerVelocity-v1"):
        gymnasium.make(task_id).close()
    out, err = capfd.readouterr()
    assert "settotalmass" not in out + err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is None  # restored


def test_other_mujoco_warnings_still_reach_the_previous_handler():
    import mujoco

    heard: list[str] = []
    mujoco.set_mju_user_warning(heard.append)
    try:
        with velocity.known_model_warnings_silenced():
            handler = mujoco.get_mju_user_warning()
            handler("compiler attribute 'settotalmass' is deprecated and will be removed")
            handler("Nan, Inf or huge value in QACC at DOF 0")
        assert heard == ["Nan, Inf or huge value in QACC at DOF 0"]
        mujoco.get_mju_user_warning()("after")  # the previous handler is back
        assert heard[-1] == "after"
    finally:
        mujoco.set_mju_user_warning(None)
