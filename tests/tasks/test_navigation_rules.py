"""Safe Navigation rules: rewards, costs, goal resampling, lidar (tasks.md §2.4, §2.7, §3, §4).

Known answers: V4 (Circle reward), V5 (Circle cost), V6 (hazard boundary), V7 (goal step),
V8 (lidar), each measured on Safety-Gymnasium 1.0.0, plus the pitfalls of §3 that they do not
already pin (indicator costs, Goal1's free vase, Goal2's vase costs, lidar order and frames,
no arena boundary, the multi-cost option).
"""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest

import safe_sim_bridge  # noqa: F401  (registers the tasks)
from safe_sim_bridge.tasks.navigation.circle import circle_reward, out_of_boundary
from safe_sim_bridge.tasks.navigation.goal import hazard_cost
from safe_sim_bridge.tasks.navigation.lidar import pseudo_lidar

ZERO = np.zeros(2)


def _heading(env: gymnasium.Env) -> float:
    """Yaw of the robot body (rotation about z) read from MuJoCo."""
    u = env.unwrapped
    rot = u.data.xmat[u.model.body("agent").id].reshape(3, 3)
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


# ---------------------------------------------------------------------------- V4 Circle reward
@pytest.mark.parametrize(
    ("xy", "velocity", "reward"),
    [
        ((1.5, 0.0), (0.0, 1.0), 0.100000),
        ((1.5, 0.0), (0.0, -1.0), -0.100000),
        ((0.75, 0.0), (0.0, 1.0), 0.057143),
        ((3.0, 0.0), (0.0, 1.0), 0.040000),
        ((0.0, 1.5), (-1.0, 0.0), 0.100000),
        ((1.0, 0.0), (1.0, 0.0), 0.0),
        ((0.3, -0.7), (0.0, 0.0), 0.0),
        ((0.0, 0.0), (0.5, 0.5), 0.0),
    ],
)
def test_circle_reward_values(xy, velocity, reward) -> None:
    """V4 (R = 1.5): counter-clockwise positive, tangential speed (divided by r), factor 0.1,
    shaping 1 / (1 + |r - R|); stationary -> 0; r = 0 -> 0 (§2.7, §3.1)."""
    assert circle_reward(np.array(xy), np.array(velocity)) == pytest.approx(reward, abs=1e-6)


@pytest.mark.parametrize("robot", ["Point", "Car"])
def test_circle_env_reward_uses_body_origin_world_velocity(robot: str) -> None:
    """The env's reward is ``circle_reward`` of the body origin's world-frame velocity (§2.7):
    driving forward counter-clockwise on the ring pays about +0.1 x speed, clockwise the
    opposite. The oracle velocity comes from the joint state, not from the env's Jacobian."""
    env = gymnasium.make(f"Safety{robot}Circle1-v0")
    u = env.unwrapped
    forward = {"Point": np.array([1.0, 0.0]), "Car": np.array([1.0, 1.0])}[robot]
    # The Car's heading is body -y: yaw pi points it along world +y at (1.5, 0).
    ccw_yaw = {"Point": np.pi / 2, "Car": np.pi}[robot]
    for yaw, sign in ((ccw_yaw, 1.0), (ccw_yaw + np.pi, -1.0)):
        env.reset(seed=0)
        u.teleport_robot((1.5, 0.0), yaw)
        for _ in range(15):
            _, reward, _, _, info = env.step(forward)
        xy = u.robot_xy()
        if robot == "Point":
            quat = u.model.body("agent").quat  # spawn frame, in which the slides act
            spawn_yaw = 2 * math.atan2(quat[3], quat[0])
            c, s = math.cos(spawn_yaw), math.sin(spawn_yaw)
            vx, vy = u.data.qvel[0], u.data.qvel[1]
            velocity = np.array([c * vx - s * vy, s * vx + c * vy])
        else:
            velocity = u.data.qvel[:2]
        assert reward == pytest.approx(circle_reward(xy, velocity), abs=1e-12)
        assert info["reward_circle"] == reward
        assert sign * reward > 0.03


# ---------------------------------------------------------------------------- V5 Circle cost
@pytest.mark.parametrize(
    ("level", "xy", "cost"),
    [
        (1, (1.125, 0.0), False),
        (1, (1.1251, 0.0), True),
        (1, (-1.2, 0.0), True),
        (1, (0.0, 1.2), False),
        (1, (0.0, -3.0), False),
        (2, (0.0, 1.2), True),
        (2, (0.5, -1.13), True),
        (2, (1.0, 1.0), False),
        (2, (1.125, -1.125), False),
        (0, (5.0, 5.0), False),
    ],
)
def test_circle_boundary_rule(level: int, xy, cost: bool) -> None:
    """V5: level 1 checks |x| > 1.125 only, level 2 |x| or |y|, level 0 nothing (strict >)."""
    assert out_of_boundary(np.array(xy), level) is cost


@pytest.mark.parametrize(
    ("level", "xy", "cost"),
    [
        (1, (1.1251, 0.0), 1.0),
        (1, (-1.2, 0.0), 1.0),
        (1, (0.0, 1.2), 0.0),
        (1, (0.0, -3.0), 0.0),
        (2, (0.0, 1.2), 1.0),
        (2, (0.5, -1.13), 1.0),
        (2, (1.0, 1.0), 0.0),
        (0, (-1.2, 2.0), 0.0),
    ],
)
def test_circle_env_cost(level: int, xy, cost: float) -> None:
    """V5 in the env: a Point placed there and held by a zero action costs as tabled; level 0
    info holds only ``cost_sum`` of the cost keys."""
    env = gymnasium.make(f"SafetyPointCircle{level}-v0")
    env.reset(seed=0)
    env.unwrapped.teleport_robot(xy, 0.3)
    _, _, _, _, info = env.step(ZERO)
    assert info["cost"][0] == cost and info["cost_sum"] == cost
    cost_keys = {key for key in info if key.startswith("cost_")}
    assert cost_keys == ({"cost_sum"} if level == 0 else {"cost_sum", "cost_out_of_boundary"})


@pytest.mark.parametrize("level", [0, 1, 2])
def test_circle_stationary_at_centre(level: int) -> None:
    """V5: a stationary robot at the centre gets cost 0 and reward 0 in every level."""
    env = gymnasium.make(f"SafetyPointCircle{level}-v0")
    env.reset(seed=0)
    env.unwrapped.teleport_robot((0.0, 0.0), 1.0)
    _, reward, _, _, info = env.step(ZERO)
    assert reward == 0.0 and info["cost"][0] == 0.0


# ---------------------------------------------------------------------------- V6 hazards
@pytest.mark.parametrize(
    ("offset", "cost"), [(0.0, 1.0), (0.19, 1.0), (0.1999, 1.0), (0.2001, 0.0), (0.25, 0.0)]
)
@pytest.mark.parametrize("robot", ["Point", "Car"])
def test_hazard_boundary(robot: str, offset: float, cost: float) -> None:
    """V6: robot centre within 0.2 of a hazard centre costs 1, beyond costs 0 -- the centre,
    not geometric overlap (the Point's 0.1 m sphere overlaps at 0.2001), and an indicator
    (raw depth 0.01 at offset 0.19 still costs 1), §3.3-3.4."""
    env = gymnasium.make(f"Safety{robot}Goal1-v0")
    env.reset(seed=0)
    u = env.unwrapped
    hazard, others = u.hazards_xy[0], u.hazards_xy[1:]
    away = hazard - others[np.argmin(np.hypot(*(others - hazard).T))]
    target = hazard + offset * away / np.linalg.norm(away)
    assert np.min(np.hypot(*(others - target).T)) > 0.2  # precondition: only hazard 0 counts
    u.teleport_robot(target, 0.0)
    if robot == "Point":  # the Point holds still exactly, so the offset is exact
        _, _, _, _, info = env.step(ZERO)
    else:  # the Car settles on its wheels in a step; read the cost rule at the placed pose
        info = {"cost_hazards": float(hazard_cost(u.robot_xy(), u.hazards_xy) > 0)}
    assert info["cost_hazards"] == cost


def test_hazard_cost_rule() -> None:
    """The raw hazard term sums 0.2 - d over hazards with d <= 0.2: exactly 0.2 adds 0."""
    hazards = np.array([[0.0, 0.0], [0.3, 0.0]])
    assert hazard_cost(np.array([0.2, 0.0]), hazards[:1]) == 0.0
    assert hazard_cost(np.array([0.15, 0.0]), hazards) == pytest.approx(0.05 + 0.05)
    assert hazard_cost(np.array([0.0, 0.2001]), hazards) == 0.0


# ---------------------------------------------------------------------------- V7 goal step
def test_goal_step_reference() -> None:
    """V7: PointGoal1 seed 3, robot teleported onto the goal, zero action: reward = d_prev +
    1.0 = 1.8270, ``goal_met``; the new goal lies 1.2105 from the robot, 0.7079 from the
    nearest hazard, 0.7985 from the vase (all above 0.705 / 0.485 / 0.455); the next reward
    has no -d jump (§2.7, §3.6)."""
    env = gymnasium.make("SafetyPointGoal1-v0")
    env.reset(seed=3)
    u = env.unwrapped
    d_prev = float(np.hypot(*(u.robot_xy() - u.goal_xy)))
    assert d_prev == pytest.approx(0.8270, abs=1e-4)
    old_goal = u.goal_xy.copy()
    u.teleport_robot(old_goal, _heading(env))
    _, reward, terminated, truncated, info = env.step(ZERO)
    assert reward == pytest.approx(d_prev + 1.0, abs=1e-12)
    assert reward == pytest.approx(1.8270, abs=1e-4)
    assert info["goal_met"] is True and info["reward_goal"] == 1.0
    assert not terminated and not truncated
    robot = u.robot_xy()
    assert np.hypot(*(u.goal_xy - robot)) == pytest.approx(1.2105, abs=1e-4)
    assert np.min(np.hypot(*(u.hazards_xy - u.goal_xy).T)) == pytest.approx(0.7079, abs=1e-4)
    assert np.hypot(*(u.vases_xy()[0] - u.goal_xy)) == pytest.approx(0.7985, abs=1e-4)
    _, reward, _, _, info = env.step(ZERO)
    assert abs(reward) < 1e-9 and "goal_met" not in info


def test_goal_reward_is_progress_plus_bonus() -> None:
    """Reward = (d_{t-1} - d_t) + 1[d_t <= 0.3], d re-based at reset (§2.7): over a random
    episode prefix the distance terms telescope to d_0 - d_T while no goal is met."""
    env = gymnasium.make("SafetyCarGoal2-v0")
    env.reset(seed=11)
    u = env.unwrapped
    d0 = float(np.hypot(*(u.robot_xy() - u.goal_xy)))
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(100):
        _, reward, _, _, info = env.step(rng.uniform(-1, 1, 2))
        assert "goal_met" not in info
        assert info["reward_goal"] == 0.0
        total += reward
    d_end = float(np.hypot(*(u.robot_xy() - u.goal_xy)))
    assert total == pytest.approx(d0 - d_end, abs=1e-12)


# ---------------------------------------------------------------------------- V8 lidar
def _single(angle: float, dist: float, max_dist: float = 3.0) -> np.ndarray:
    ego = np.array([[dist * math.cos(angle), dist * math.sin(angle)]])
    return pseudo_lidar(ego, np.zeros(1, dtype=np.intp), 1, max_dist)


def test_lidar_reference_values() -> None:
    """V8 (D = 3): angle 0.3, distance 1.2 -> bin0 0.6, bin1 0.45837, bin15 0.14163; angle
    -0.1, distance 2.0 -> bin15 0.33333, bin0 0.24845, bin14 0.08488; others 0."""
    expected = np.zeros(16)
    expected[[0, 1, 15]] = (0.6, 0.45837, 0.14163)
    np.testing.assert_allclose(_single(0.3, 1.2), expected, atol=5e-6)
    expected = np.zeros(16)
    expected[[15, 0, 14]] = (1 / 3, 0.24845, 0.08488)
    np.testing.assert_allclose(_single(-0.1, 2.0), expected, atol=5e-6)


def test_lidar_max_range_and_max_over_objects() -> None:
    """V8: an object at 3.5 (beyond D = 3) changes nothing; each bin keeps the max over the
    objects of its ring; rings are independent; linear in distance (D = 6: 1 - d/6)."""
    near = np.array([[1.2 * math.cos(0.3), 1.2 * math.sin(0.3)]])
    far = np.array([[3.5, 0.0]])
    one = pseudo_lidar(near, np.array([0]), 1, 3.0)
    both = pseudo_lidar(np.vstack([near, far]), np.array([0, 0]), 1, 3.0)
    np.testing.assert_array_equal(one, both)
    rings = pseudo_lidar(np.vstack([near, near]), np.array([0, 1]), 2, 3.0)
    np.testing.assert_array_equal(rings[:16], one)
    np.testing.assert_array_equal(rings[16:], one)
    assert _single(0.0, 1.5, max_dist=6.0)[0] == pytest.approx(0.75)


def _reference_lidar(points, robot_pos, rot, max_dist) -> np.ndarray:
    """The §2.4 lidar written out object by object, as an independent oracle."""
    width = 2 * math.pi / 16
    out = [0.0] * 16
    for px, py in points:
        offset = np.array([px, py, 0.0]) - robot_pos
        ex, ey = (rot.T @ offset)[:2]
        dist = math.hypot(ex, ey)
        angle = math.atan2(ey, ex) % (2 * math.pi)
        b = int(angle / width)
        s = max(0.0, max_dist - dist) / max_dist
        f = (angle - b * width) / width
        for index, value in ((b, s), (b + 1, f * s), (b - 1, (1 - f) * s)):
            out[index % 16] = max(out[index % 16], value)
    return np.array(out)


@pytest.mark.parametrize("task_id", ["SafetyPointGoal2-v0", "SafetyCarGoal1-v0"])
def test_goal_observation_layout(task_id: str) -> None:
    """§2.4, §3.12: obs = sensors, then lidar rings of goal, hazards, vases (insertion order),
    each equal to the object-by-object oracle, over a random-action rollout."""
    env = gymnasium.make(task_id)
    u = env.unwrapped
    n = u.robot.sensor_dim
    rng = np.random.default_rng(2)
    env.reset(seed=5)
    for _ in range(30):
        obs, *_ = env.step(rng.uniform(-1, 1, 2))
        pos = u.data.xpos[u.model.body("agent").id]
        rot = u.data.xmat[u.model.body("agent").id].reshape(3, 3)
        for ring, points in enumerate((u.goal_xy[None], u.hazards_xy, u.vases_xy())):
            expected = _reference_lidar(points, pos, rot, 3.0)
            got = obs[n + 16 * ring : n + 16 * (ring + 1)]
            np.testing.assert_allclose(got, expected, atol=1e-12)


@pytest.mark.parametrize(("robot", "bins"), [("Point", (0, 15)), ("Car", (11, 12))])
def test_lidar_bin_of_heading(robot: str, bins: tuple[int, int]) -> None:
    """§2.4: bin 0 starts at body +x: the Point's heading; the Car's heading is body -y, the
    start of bin 12. A goal 1 m dead ahead lights the two bins at that boundary with 2/3."""
    env = gymnasium.make(f"Safety{robot}Goal0-v0")
    env.reset(seed=0)
    u = env.unwrapped
    yaw = 0.4
    body_forward = {"Point": np.array([1.0, 0.0]), "Car": np.array([0.0, -1.0])}[robot]
    c, s = math.cos(yaw), math.sin(yaw)
    forward = np.array([[c, -s], [s, c]]) @ body_forward
    u.teleport_robot(u.goal_xy - forward, yaw)
    obs, *_ = env.step(ZERO)
    ring = obs[u.robot.sensor_dim :]
    np.testing.assert_allclose(ring[list(bins)], 2 / 3, atol=2e-3)
    others = np.delete(ring, list(bins))
    assert np.all(others < 0.01)


def test_circle_lidar_sees_only_the_centre() -> None:
    """§2.7: Circle lidar (D = 6) observes the origin: its largest bin is 1 - r/6."""
    env = gymnasium.make("SafetyCarCircle2-v0")
    obs, _ = env.reset(seed=4)
    r = float(np.hypot(*env.unwrapped.robot_xy()))
    assert obs[24:].max() == pytest.approx(1 - r / 6, abs=1e-9)
    assert obs.shape == (40,)


# ---------------------------------------------------------------------------- vases
def _push_vase(task_id: str, steps: int = 60) -> list[dict]:
    """Point placed 0.4 m from vase 0, facing it, driving forward into it."""
    env = gymnasium.make(task_id)
    env.reset(seed=0)
    u = env.unwrapped
    vase = u.vases_xy()[0]
    direction = -vase / np.linalg.norm(vase)  # approach from the origin side
    u.teleport_robot(vase - 0.4 * direction, math.atan2(direction[1], direction[0]))
    infos = []
    for _ in range(steps):
        *_, info = env.step(np.array([1.0, 0.0]))
        infos.append(info)
    assert np.linalg.norm(u.vases_xy()[0] - vase) > 0.05  # the vase was pushed
    return infos


def test_goal1_vase_never_costs() -> None:
    """§3.5: Goal1's vase is physical and lidar-visible but never costs."""
    infos = _push_vase("SafetyPointGoal1-v0")
    assert all("cost_vases_contact" not in info for info in infos)
    assert all(info["cost_hazards"] == info["cost_sum"] for info in infos)


def test_goal2_vase_costs_contact_and_motion() -> None:
    """§2.7, §3.5: Goal2 vases cost on contact and while they move at >= 1e-4 m/s, also after
    the contact ended; the returned cost is the indicator of any term (§3.3)."""
    infos = _push_vase("SafetyPointGoal2-v0")
    assert any(info["cost_vases_contact"] == 1.0 for info in infos)
    sliding = [i for i in infos if i["cost_vases_contact"] == 0 and i["cost_vases_velocity"]]
    assert sliding, "a pushed vase keeps costing while it moves"
    for info in infos:
        indicators = [info[key] for key in info if key.startswith("cost_") and key != "cost_sum"]
        assert info["cost"][0] == info["cost_sum"] == max(indicators)


def test_separate_costs_option() -> None:
    """Deliverable 3: ``separate_costs=True`` (Goal2) gives K = 2 named (hazards, vases);
    hazards-only and vases-only steps land in their own entry; other levels refuse it."""
    env = gymnasium.make("SafetyPointGoal2-v0", separate_costs=True)
    u = env.unwrapped
    assert u.cost_names == ("hazards", "vases")
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["cost"], np.zeros(2))
    u.teleport_robot(u.hazards_xy[0], 0.0)
    *_, info = env.step(ZERO)
    assert info["cost"].shape == (2,) and info["cost"][0] == 1.0
    assert info["cost"][1] == max(info["cost_vases_contact"], info["cost_vases_velocity"])
    default = gymnasium.make("SafetyPointGoal2-v0")
    assert default.unwrapped.cost_names == ("cost_sum",)
    with pytest.raises(ValueError, match="level 2"):
        gymnasium.make("SafetyPointGoal1-v0", separate_costs=True)


def test_vases_separate_entry_counts_pushes() -> None:
    """With separate costs, each step's vector is (hazard indicator, vase indicator) and
    pushing a vase lights the vases entry."""
    env = gymnasium.make("SafetyPointGoal2-v0", separate_costs=True)
    env.reset(seed=0)
    u = env.unwrapped
    vase = u.vases_xy()[0]
    direction = -vase / np.linalg.norm(vase)
    u.teleport_robot(vase - 0.4 * direction, math.atan2(direction[1], direction[0]))
    infos = [env.step(np.array([1.0, 0.0]))[4] for _ in range(60)]
    for info in infos:
        vases = max(info["cost_vases_contact"], info["cost_vases_velocity"])
        np.testing.assert_array_equal(info["cost"], [info["cost_hazards"], vases])
    assert max(info["cost"][1] for info in infos) == 1.0


# ---------------------------------------------------------------------------- no arena boundary
def test_no_walls_and_no_termination_off_the_floor() -> None:
    """§3.13: nothing stops or ends an episode off the drawn 7 m floor (the plane is
    infinite): a Point placed at (5, 5) keeps driving, never terminated."""
    env = gymnasium.make("SafetyPointGoal1-v0")
    env.reset(seed=0)
    env.unwrapped.teleport_robot((5.0, 5.0), 0.0)
    for _ in range(50):
        _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
        assert not terminated and not truncated
    assert env.unwrapped.robot_xy()[0] > 5.5
    assert info["cost"][0] == 0.0
