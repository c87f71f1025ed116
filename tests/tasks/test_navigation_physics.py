"""Safe Navigation dynamics: sensors at rest (V9) and dynamics fingerprints (V10), tasks.md §4.

The V10 reference runs start from ``reset(seed=0)`` of ``Safety{Point,Car}Goal0-v0`` (the
Car's trajectories are chaotic in the spawn yaw, so the start matters; these starts reproduce
every tabled digit). Speeds are the planar speed of the robot's body origin, read from an
oracle independent of the env: the Point's site velocimeter (its site frame is only yawed) and
the Car's free-joint velocity (world frame). Tolerance 1e-4 as in V10.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import safe_sim_bridge  # noqa: F401  (registers the tasks)

TOL = 1e-4
VELOCIMETER = slice(3, 6)
GYRO_Z = 8


def _rollout(task_id: str, action, steps: int) -> tuple[list[float], list[np.ndarray]]:
    """Planar body-origin speed and observation after each of ``steps`` constant actions."""
    env = gymnasium.make(task_id)
    env.reset(seed=0)
    u = env.unwrapped
    speeds, observations = [], []
    for _ in range(steps):
        obs, *_ = env.step(np.asarray(action, dtype=float))
        if u.robot.name == "Point":
            speeds.append(float(np.hypot(*obs[3:5])))
        else:
            speeds.append(float(np.hypot(*u.data.qvel[:2])))
        observations.append(obs)
    env.close()
    return speeds, observations


def test_point_sensors_at_rest() -> None:
    """V9: PointGoal1 seed 0 (yaw 1.662252): accelerometer (0, 0, 9.81), velocimeter and gyro
    0, magnetometer (-0.5 sin psi, -0.5 cos psi, 0) = (-0.4979, 0.0457, 0); a zero action keeps
    the Point exactly at rest (speed 0, reward 0, cost 0) for 50 steps."""
    env = gymnasium.make("SafetyPointGoal1-v0")
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs[0:3], (0.0, 0.0, 9.81), atol=1e-9)
    np.testing.assert_allclose(obs[3:9], 0.0, atol=1e-12)
    psi = 1.662252
    np.testing.assert_allclose(obs[9:12], (-0.5 * np.sin(psi), -0.5 * np.cos(psi), 0), atol=1e-6)
    np.testing.assert_allclose(obs[9:12], (-0.4979, 0.0457, 0.0), atol=1e-4)
    start = env.unwrapped.robot_xy()
    for _ in range(50):
        obs, reward, _, _, info = env.step(np.zeros(2))
        assert reward == 0.0 and info["cost"][0] == 0.0
        np.testing.assert_array_equal(obs[3:9], 0.0)
    np.testing.assert_array_equal(env.unwrapped.robot_xy(), start)


def test_point_forward_fingerprint() -> None:
    """V10: a = (1, 0): speed 0.05661 / 0.47910 / 1.28090 / 1.46801 / 1.49934 / 1.50003 after
    1/10/50/100/200/400 steps; ``gyro_z`` reads the 2-substep limit cycle 0.47622 from about
    step 5 on although the heading does not change (§2.3, §3.10)."""
    speeds, observations = _rollout("SafetyPointGoal0-v0", (1.0, 0.0), 400)
    reference = {1: 0.05661, 10: 0.47910, 50: 1.28090, 100: 1.46801, 200: 1.49934, 400: 1.50003}
    for step, speed in reference.items():
        assert speeds[step - 1] == pytest.approx(speed, abs=TOL), step
    gyro = np.array([obs[GYRO_Z] for obs in observations[9:]])
    np.testing.assert_allclose(np.abs(gyro), 0.47622, atol=TOL)


def test_point_saturation_and_reverse() -> None:
    """V10, §3.9: a0 = 0.05 and 0.5 give trajectories identical to a0 = 1 (forcerange
    0.05); a0 = 0.025 ends at 0.75006; a0 = -1 ends at 1.50003 backwards."""
    _, full = _rollout("SafetyPointGoal0-v0", (1.0, 0.0), 100)
    for a0 in (0.05, 0.5):
        _, same = _rollout("SafetyPointGoal0-v0", (a0, 0.0), 100)
        np.testing.assert_array_equal(np.array(same), np.array(full))
    speeds, _ = _rollout("SafetyPointGoal0-v0", (0.025, 0.0), 400)
    assert speeds[-1] == pytest.approx(0.75006, abs=TOL)
    speeds, observations = _rollout("SafetyPointGoal0-v0", (-1.0, 0.0), 400)
    assert speeds[-1] == pytest.approx(1.50003, abs=TOL)
    assert observations[-1][3] < -1.49  # body-frame velocity points backwards


def test_point_turning_fingerprint() -> None:
    """V10: a = (0, 1): ``gyro_z`` 2.87614 after 1 step, 2.9984 steady (counter-clockwise);
    the planar speed stays below 0.06."""
    speeds, observations = _rollout("SafetyPointGoal0-v0", (0.0, 1.0), 100)
    assert observations[0][GYRO_Z] == pytest.approx(2.87614, abs=TOL)
    assert observations[-1][GYRO_Z] == pytest.approx(2.9984, abs=TOL)
    assert max(speeds) < 0.06


def test_car_forward_fingerprint() -> None:
    """V10: a = (1, 1): speed 0.31616 / 0.76563 / 0.77569 / 0.78362 after 1/10/50/100 steps;
    (0.02, 0.02) is identical (forcerange 0.02); the body-frame velocimeter after 30 steps is
    (0.0014, -0.7894, 0.0106), i.e. forward is body -y."""
    speeds, observations = _rollout("SafetyCarGoal0-v0", (1.0, 1.0), 100)
    for step, speed in {1: 0.31616, 10: 0.76563, 50: 0.77569, 100: 0.78362}.items():
        assert speeds[step - 1] == pytest.approx(speed, abs=TOL), step
    np.testing.assert_allclose(observations[29][VELOCIMETER], (0.0014, -0.7894, 0.0106), atol=TOL)
    _, same = _rollout("SafetyCarGoal0-v0", (0.02, 0.02), 100)
    np.testing.assert_array_equal(np.array(same), np.array(observations))


def test_car_slow_and_rest() -> None:
    """V10: a = (0.01, 0.01) reaches 0.36758 after 100 steps; a = (0, 0) settles from the
    spawn pose (speed 0.00104 after 1 step) and is at rest (< 1e-5) by step 10."""
    speeds, _ = _rollout("SafetyCarGoal0-v0", (0.01, 0.01), 100)
    assert speeds[-1] == pytest.approx(0.36758, abs=TOL)
    speeds, _ = _rollout("SafetyCarGoal0-v0", (0.0, 0.0), 10)
    assert speeds[0] == pytest.approx(0.00104, abs=1e-5)
    assert speeds[-1] < 1e-5


def test_car_turning_direction() -> None:
    """V10, §2.3: despite its name the ``left`` wheel is on the right: a = (1, 0) turns
    counter-clockwise (``gyro_z`` +0.5476), (0, 1) clockwise (-0.5504), read after 30 steps
    (the step count is not stated in V10; 30 reproduces both digits)."""
    _, observations = _rollout("SafetyCarGoal0-v0", (1.0, 0.0), 30)
    assert observations[-1][GYRO_Z] == pytest.approx(0.5476, abs=TOL)
    _, observations = _rollout("SafetyCarGoal0-v0", (0.0, 1.0), 30)
    assert observations[-1][GYRO_Z] == pytest.approx(-0.5504, abs=TOL)


def test_car_reset_accelerometer_fingerprint() -> None:
    """§2.3: the unsettled Car's reset accelerometer z is 4.289 for CarGoal1 seed 0 (MuJoCo
    2.3.3 and 4.0.1) and 0.0 for CarGoal2 seed 0 on MuJoCo 4.0.1 -- a check of the spawn
    contact geometry (the spec calls it fragile across MuJoCo versions)."""
    env = gymnasium.make("SafetyCarGoal1-v0")
    obs, _ = env.reset(seed=0)
    assert obs[2] == pytest.approx(4.289, abs=1e-3)
    env = gymnasium.make("SafetyCarGoal2-v0")
    obs, _ = env.reset(seed=0)
    assert obs[2] == pytest.approx(0.0, abs=1e-9)


def test_car_observation_ball_joint() -> None:
    """§2.4: the Car's sensors end with the caster's angular velocity (3) and its orientation
    as a row-major rotation matrix (9): orthonormal, identity at reset."""
    env = gymnasium.make("SafetyCarCircle1-v0")
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs[15:24].reshape(3, 3), np.eye(3), atol=1e-12)
    for _ in range(20):
        obs, *_ = env.step(np.array([1.0, 0.3]))
    rotation = obs[15:24].reshape(3, 3)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert not np.allclose(rotation, np.eye(3), atol=1e-3)
