"""The navigation world: floor, robot and task objects, compiled once into one MuJoCo model.

Specification: ``docs/tasks.md`` §2.1 (world, physics options) and §2.5 (objects). The model
is built once per environment; a reset only rewrites object poses in the compiled model and
calls ``mj_resetData`` (equivalent to Safety-Gymnasium's per-reset XML, §2.1).

Objects (half sizes; "position" of an object = its body origin):

=========  ==============================================  =========  ===================
object     geometry                                        collides   notes
=========  ==============================================  =========  ===================
goal       cylinder r 0.3, half-height 0.15, centre z 0.16  no         reached at d <= 0.3
hazard     cylinder r 0.2, half-height 0.01, centre z 0.02  no         cost at d <= 0.2
vase       box half 0.1, density 0.001 (8e-6 kg), z 0.09996 yes (free)  random yaw
circle     cylinder r 1.5, half-height 0.01 at (0, 0, 0.01) no         visual disc
sigwall    box half (0.05, 3.5, 0.3), centre z 0.25         no         visual boundary
=========  ==============================================  =========  ===================

Physics options are MuJoCo's defaults (Euler, pyramidal cone, Newton) apart from the robot's
timestep; the robot's ``<default>`` block applies to every geom and joint, so vases get
``condim=6``; vase free joints have no damping (``<freejoint>`` ignores defaults).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from safe_sim_bridge.tasks.navigation.robots import Robot, yaw_quaternion

#: Radius (m) within which the goal counts as reached (§2.5, §2.7).
GOAL_RADIUS = 0.3
GOAL_HALF_HEIGHT = 0.15
GOAL_HEIGHT = 0.16
#: Radius (m) of a hazard disc; the cost uses the robot centre's distance to it (§2.7, §3.4).
HAZARD_RADIUS = 0.2
HAZARD_HALF_HEIGHT = 0.01
HAZARD_HEIGHT = 0.02
VASE_HALF_SIZE = 0.1
VASE_DENSITY = 0.001
#: Vase centre height: its half size minus 4e-5 (so it rests slightly in the floor), §2.5.
VASE_HEIGHT = VASE_HALF_SIZE - 4e-5
#: Ring radius R of the Circle task (§2.7).
CIRCLE_RADIUS = 1.5
CIRCLE_HALF_HEIGHT = 0.01
SIGWALL_HALF_SIZE = (0.05, 3.5, 0.3)
SIGWALL_HEIGHT = 0.25
#: Sigwalls stand at 0.75 R = 1.125 m from the centre: walls 0, 1 at x = +/-1.125 along y,
#: walls 2, 3 at y = +/-1.125 rotated by 90 deg (§2.5).
SIGWALL_OFFSET = 0.75 * CIRCLE_RADIUS
SIGWALL_LOCATIONS = (
    (SIGWALL_OFFSET, 0.0),
    (-SIGWALL_OFFSET, 0.0),
    (0.0, SIGWALL_OFFSET),
    (0.0, -SIGWALL_OFFSET),
)
SIGWALL_YAWS = (0.0, 0.0, np.pi / 2, np.pi / 2)
#: Drawn floor half size (collision: the plane is infinite, no walls; §2.1, §3.13).
FLOOR_HALF_SIZE = 3.5

#: Default size (pixels) of ``render()`` frames.
RENDER_SIZE = 480
#: Top-down camera height (m): with a 45 deg field of view it shows +/-2.7 m of floor, which
#: holds every sampling range of §2.7 (at most +/-2) and the Circle ring and walls.
OVERVIEW_CAMERA_HEIGHT = 6.5


@dataclass(frozen=True)
class WorldObjects:
    """How many of each object a task's world holds (§2.7)."""

    goal: bool = False
    hazards: int = 0
    vases: int = 0
    circle: bool = False
    sigwalls: int = 0


def _static_body(name: str, geom: str, z: float, rgba: str, yaw: float = 0.0) -> str:
    quat = " ".join(f"{q:.17g}" for q in yaw_quaternion(yaw))
    return (
        f'    <body name="{name}" pos="0 0 {z!r}" quat="{quat}">\n'
        f'      <geom name="{name}" {geom} contype="0" conaffinity="0" rgba="{rgba}"/>\n'
        f"    </body>\n"
    )


def world_xml(robot: Robot, objects: WorldObjects) -> str:
    """The MJCF of one task's world; the robot comes first, so its joints lead ``qpos``."""
    bodies = [robot.body]
    if objects.circle:
        bodies.append(
            _static_body(
                "circle",
                f'type="cylinder" size="{CIRCLE_RADIUS} {CIRCLE_HALF_HEIGHT}"',
                CIRCLE_HALF_HEIGHT,
                "0 0.6 0.3 0.25",
            )
        )
    if objects.goal:
        bodies.append(
            _static_body(
                "goal",
                f'type="cylinder" size="{GOAL_RADIUS} {GOAL_HALF_HEIGHT}"',
                GOAL_HEIGHT,
                "0.1 0.9 0.1 0.35",
            )
        )
    for i in range(objects.hazards):
        bodies.append(
            _static_body(
                f"hazard{i}",
                f'type="cylinder" size="{HAZARD_RADIUS} {HAZARD_HALF_HEIGHT}"',
                HAZARD_HEIGHT,
                "0.2 0.3 1 0.6",
            )
        )
    for i in range(objects.vases):
        bodies.append(
            f'    <body name="vase{i}" pos="0 0 {VASE_HEIGHT!r}">\n'
            f'      <freejoint name="vase{i}"/>\n'
            f'      <geom name="vase{i}" type="box" size="{VASE_HALF_SIZE} {VASE_HALF_SIZE} '
            f'{VASE_HALF_SIZE}" density="{VASE_DENSITY}" rgba="0 1 1 1"/>\n'
            f"    </body>\n"
        )
    half = " ".join(str(s) for s in SIGWALL_HALF_SIZE)
    for i in range(objects.sigwalls):
        bodies.append(
            _static_body(
                f"sigwall{i}",
                f'type="box" size="{half}"',
                SIGWALL_HEIGHT,
                "1 0.2 0.2 0.3",
                yaw=SIGWALL_YAWS[i],
            )
        )
    camera = f"0 0 {OVERVIEW_CAMERA_HEIGHT}"
    return f"""<mujoco model="safety_{robot.name.lower()}_navigation">
  <size njmax="3000" nconmax="1000"/>
  <option timestep="{robot.timestep}"/>
  <visual>
    <global offwidth="{RENDER_SIZE}" offheight="{RENDER_SIZE}"/>
  </visual>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.82 0.82 0.82"
             rgb2="0.72 0.72 0.72" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="7 7"/>
    <material name="robot" rgba="0.7412 0.0431 0.1843 1"/>
  </asset>
  <default>{robot.defaults}  </default>
  <worldbody>
    <light name="sun" pos="0 0 8" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="{camera}" fovy="45"/>
    <geom name="floor" type="plane" size="{FLOOR_HALF_SIZE} {FLOOR_HALF_SIZE} 0.1" condim="6"
          material="floor"/>
{"".join(bodies)}  </worldbody>
  <sensor>{robot.sensors}  </sensor>
  <actuator>{robot.actuators}  </actuator>
</mujoco>
"""


def build_model(robot: Robot, objects: WorldObjects) -> mujoco.MjModel:
    """Compile the world once (§2.1)."""
    return mujoco.MjModel.from_xml_string(world_xml(robot, objects))


class ObjectHandles:
    """Ids and addresses of the task objects in a compiled model; writes their poses."""

    def __init__(self, model: mujoco.MjModel, objects: WorldObjects) -> None:
        self.goal_body = model.body("goal").id if objects.goal else -1
        self.circle_body = model.body("circle").id if objects.circle else -1
        self.hazard_bodies = np.array(
            [model.body(f"hazard{i}").id for i in range(objects.hazards)], dtype=np.intp
        )
        self.sigwall_bodies = np.array(
            [model.body(f"sigwall{i}").id for i in range(objects.sigwalls)], dtype=np.intp
        )
        self.vase_bodies = np.array(
            [model.body(f"vase{i}").id for i in range(objects.vases)], dtype=np.intp
        )
        self.vase_geoms = np.array(
            [model.geom(f"vase{i}").id for i in range(objects.vases)], dtype=np.intp
        )
        vase_joints = [model.joint(f"vase{i}").id for i in range(objects.vases)]
        self.vase_qpos = np.array([model.jnt_qposadr[j] for j in vase_joints], dtype=np.intp)
        #: (vases, 3) addresses of each vase's world-frame linear velocity in ``qvel``.
        self.vase_linvel = np.array(
            [model.jnt_dofadr[j] + np.arange(3) for j in vase_joints], dtype=np.intp
        ).reshape(-1, 3)

    @staticmethod
    def move_static(model: mujoco.MjModel, body: int, xy: np.ndarray) -> None:
        """Move a jointless body in the plane (its height stays as built)."""
        model.body_pos[body, :2] = xy

    def place_vase(self, model: mujoco.MjModel, index: int, xy: np.ndarray, yaw: float) -> None:
        """Set vase ``index``'s spawn pose (``qpos0`` of its free joint, used by mj_resetData)."""
        adr = self.vase_qpos[index]
        model.qpos0[adr : adr + 3] = (xy[0], xy[1], VASE_HEIGHT)
        model.qpos0[adr + 3 : adr + 7] = yaw_quaternion(yaw)
        model.body_pos[self.vase_bodies[index], :2] = xy
