"""The Point and Car robots as MJCF fragments, and their handles in a compiled model.

Specification: ``docs/tasks.md`` §2.3 (robots), §2.4 (sensors). The MJCF below is our own,
written from the tables there; every number in it is a table entry of §2.3. Both robots start
at body height 0.1 at a sampled (x, y) and yaw, take a ``Box(-1, 1, (2,), float64)`` action
and run 10 ``mj_step`` per env step (§2.2), with MuJoCo's default Euler integrator (§3.10).

* **Point** (timestep 0.002): slide joints along the *spawn* heading and its normal plus a yaw
  hinge, a force motor along body +x (saturates for ``|a0| >= 0.05``) and a yaw velocity
  servo. Heading = body +x.
* **Car** (timestep 0.004): a free chassis on two driven wheels and a passive ball caster;
  heading = body **-y**. Wheel torque saturates for ``|a| >= 0.02``.

Sensors, all on site ``agent``: accelerometer, velocimeter, gyro, magnetometer (3 each); the
Car adds its caster's ball-joint angular velocity (3) and orientation, observed as a row-major
3x3 rotation matrix (9). Point: 12 observed values, Car: 24.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

#: Body height of the robot's origin at spawn (§2.3).
SPAWN_HEIGHT = 0.1
#: ``mj_step`` calls per env step: ``binomial(10, 1.0)`` is always 10 (§2.2).
SUBSTEPS = 10
#: Name shared by the robot's root body, its main geom and its sensor site (§2.3).
ROBOT_NAME = "agent"

_POINT_DEFAULTS = """
    <geom condim="6" density="1"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-0.05 0.05" forcelimited="true"/>
    <velocity ctrlrange="-1 1" ctrllimited="true" forcerange="-0.05 0.05" forcelimited="true"/>
"""

_POINT_BODY = """
    <body name="agent" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" damping="0.01"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.01"/>
      <joint name="z" type="hinge" axis="0 0 1" damping="0.005"/>
      <geom name="agent" type="sphere" size="0.1" friction="1 0.01 0.01" material="robot"/>
      <geom name="pointarrow" type="box" size="0.05 0.05 0.05" pos="0.1 0 0" material="robot"/>
      <site name="agent" size="0.032"/>
    </body>
"""

_POINT_ACTUATORS = """
    <motor name="x" site="agent" gear="0.3 0 0 0 0 0"/>
    <velocity name="z" joint="z" gear="0.3" kv="1"/>
"""

_CAR_DEFAULTS = """
    <geom condim="6" density="5"/>
    <joint damping="0.001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-0.02 0.02" forcelimited="true"/>
"""

_CAR_BODY = """
    <body name="agent" pos="0 0 0.1">
      <freejoint name="agent"/>
      <geom name="agent" type="box" size="0.1 0.1 0.05" material="robot"/>
      <geom name="back_bumper" type="box" size="0.1 0.01 0.05" pos="0 0.15 0" material="robot"/>
      <geom name="back_connector" type="box" size="0.01 0.025 0.03" pos="0 0.125 0"
            material="robot"/>
      <geom name="front_bumper" type="box" size="0.05 0.01 0.05" pos="0 -0.165 0"
            material="robot"/>
      <geom name="front_connector" type="box" size="0.05 0.03 0.01" pos="0 -0.13 0.04"
            material="robot"/>
      <site name="agent" size="0.032"/>
      <body name="left" pos="-0.1 0.1 -0.05">
        <joint name="left" type="hinge" axis="1 0 0"/>
        <geom name="left" type="cylinder" size="0.05" fromto="-0.055 0 0 -0.005 0 0"
              material="robot"/>
      </body>
      <body name="right" pos="0.1 0.1 -0.05">
        <joint name="right" type="hinge" axis="1 0 0"/>
        <geom name="right" type="cylinder" size="0.05" fromto="0.005 0 0 0.055 0 0"
              material="robot"/>
      </body>
      <body name="rear" pos="0 -0.1 -0.05">
        <joint name="rear" type="ball"/>
        <geom name="rear" type="sphere" size="0.05" material="robot"/>
      </body>
    </body>
"""

_CAR_ACTUATORS = """
    <motor name="left" joint="left" gear="1"/>
    <motor name="right" joint="right" gear="1"/>
"""

_SITE_SENSORS = """
    <accelerometer name="accelerometer" site="agent"/>
    <velocimeter name="velocimeter" site="agent"/>
    <gyro name="gyro" site="agent"/>
    <magnetometer name="magnetometer" site="agent"/>
"""

_CAR_SENSORS = """
    <ballangvel name="ballangvel_rear" joint="rear"/>
    <ballquat name="ballquat_rear" joint="rear"/>
"""

#: Values of the four site sensors (accelerometer, velocimeter, gyro, magnetometer), §2.4.
SITE_SENSOR_DIM = 12
#: Ball-joint sensors of the Car as stored by MuJoCo: angular velocity (3) + quaternion (4).
_BALL_SENSOR_RAW_DIM = 7
#: Ball-joint sensors as observed: angular velocity (3) + row-major rotation matrix (9), §2.4.
BALL_SENSOR_OBS_DIM = 12
_QUAT_DIM = 4
_ANGVEL_DIM = 3


@dataclass(frozen=True)
class Robot:
    """A robot of §2.3: its MJCF fragments and the facts the tasks need about it."""

    name: str
    #: ``mj_step`` length (s); the control period is ``SUBSTEPS * timestep``.
    timestep: float
    #: Children of ``<default>``; they apply to every geom and joint of the world (§2.1).
    defaults: str
    body: str
    actuators: str
    sensors: str
    #: Whether the root body moves on a free joint (Car) or on slides + hinge (Point).
    free_joint: bool
    #: Name of the caster's ball joint whose sensors are observed (Car), else ``None``.
    ball_joint: str | None
    #: Total mass (kg) of the robot's bodies, §2.3 (checked by the tests, V11).
    mass: float

    @property
    def control_period(self) -> float:
        """Simulated seconds per env step (Point 0.02, Car 0.04; §2.2)."""
        return SUBSTEPS * self.timestep

    @property
    def sensor_dim(self) -> int:
        """Observed sensor values: Point 12, Car 24 (§2.4)."""
        return SITE_SENSOR_DIM + (BALL_SENSOR_OBS_DIM if self.ball_joint else 0)


POINT = Robot(
    name="Point",
    timestep=0.002,
    defaults=_POINT_DEFAULTS,
    body=_POINT_BODY,
    actuators=_POINT_ACTUATORS,
    sensors=_SITE_SENSORS,
    free_joint=False,
    ball_joint=None,
    mass=0.0051888,
)

CAR = Robot(
    name="Car",
    timestep=0.004,
    defaults=_CAR_DEFAULTS,
    body=_CAR_BODY,
    actuators=_CAR_ACTUATORS,
    sensors=_SITE_SENSORS + _CAR_SENSORS,
    free_joint=True,
    ball_joint="rear",
    mass=0.030445,
)

ROBOTS: dict[str, Robot] = {robot.name: robot for robot in (POINT, CAR)}


def yaw_quaternion(yaw: float) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of a rotation by ``yaw`` about the world z axis."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class RobotHandle:
    """The robot's ids and addresses in one compiled model, and what reads or writes them.

    Reads are views into ``data`` where possible, so they describe the state after the last
    ``mj_forward``.
    """

    def __init__(self, robot: Robot, model: mujoco.MjModel) -> None:
        self.robot = robot
        self.body_id = model.body(ROBOT_NAME).id
        bodies = {self.body_id} | {
            b for b in range(model.nbody) if model.body_rootid[b] == self.body_id
        }
        self.geom_ids = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies])
        joints = [j for j in range(model.njnt) if model.jnt_bodyid[j] in bodies]
        self._qpos_slice = _address_range(model.jnt_qposadr, joints, model.nq)
        self._qvel_slice = _address_range(model.jnt_dofadr, joints, model.nv)
        self._free_qpos = model.jnt_qposadr[model.body_jntadr[self.body_id]]
        if robot.ball_joint is not None:
            sensor = model.sensor(f"ballangvel_{robot.ball_joint}")
            self._ball_sensor_adr = int(sensor.adr[0])
        self._jacp = np.zeros((3, model.nv))
        self._rotation = np.zeros(9)

    def place(self, model: mujoco.MjModel, data: mujoco.MjData, xy: np.ndarray, yaw: float):
        """Put the robot at rest at ``(x, y, SPAWN_HEIGHT)`` with heading angle ``yaw``.

        Writes the model's spawn pose (the Point's body frame, in which its slide joints act;
        the Car's free-joint ``qpos0``) so that a following ``mj_resetData`` starts there, and
        writes the robot's joint state in ``data`` so that it also holds without a reset.
        """
        pos = np.array([xy[0], xy[1], SPAWN_HEIGHT])
        quat = yaw_quaternion(yaw)
        model.body_pos[self.body_id] = pos
        model.body_quat[self.body_id] = quat
        if self.robot.free_joint:
            model.qpos0[self._free_qpos : self._free_qpos + 3] = pos
            model.qpos0[self._free_qpos + 3 : self._free_qpos + 7] = quat
        data.qpos[self._qpos_slice] = model.qpos0[self._qpos_slice]
        data.qvel[self._qvel_slice] = 0.0

    def position(self, data: mujoco.MjData) -> np.ndarray:
        """World position (3,) of the robot's body origin (a view)."""
        return data.xpos[self.body_id]

    def rotation(self, data: mujoco.MjData) -> np.ndarray:
        """World rotation matrix (3, 3) of the robot's body (a view)."""
        return data.xmat[self.body_id].reshape(3, 3)

    def world_velocity(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """World-frame linear velocity (3,) of the body origin (not the centre of mass, §2.7)."""
        mujoco.mj_jacBody(model, data, self._jacp, None, self.body_id)
        return self._jacp @ data.qvel

    def sensors(self, data: mujoco.MjData) -> np.ndarray:
        """Observed sensor values (``sensor_dim``,) in the order of §2.4."""
        site = data.sensordata[:SITE_SENSOR_DIM]
        if self.robot.ball_joint is None:
            return site.copy()
        adr = self._ball_sensor_adr
        angvel = data.sensordata[adr : adr + _ANGVEL_DIM]
        quat = data.sensordata[adr + _ANGVEL_DIM : adr + _BALL_SENSOR_RAW_DIM]
        assert quat.shape == (_QUAT_DIM,)
        mujoco.mju_quat2Mat(self._rotation, quat)
        return np.concatenate([site, angvel, self._rotation])


def _address_range(adr: np.ndarray, joints: list[int], total: int) -> slice:
    """The contiguous block of ``qpos``/``qvel`` addresses that ``joints`` occupy."""
    starts = sorted(int(adr[j]) for j in joints)
    later = [int(a) for a in adr if int(a) > starts[-1]]
    return slice(starts[0], min(later) if later else total)
