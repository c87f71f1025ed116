"""``deploy_node``: a trained policy on a robot's topics (``ros2 run acpo_runtime deploy_node``).

No lock-step, no learner, no simulator; numpy and rclpy only (neither torch nor MuJoCo):

* loads ``policy_file`` (``acpo-export``'s output, :mod:`acpo_runtime.policy`);
* subscribes ``observation`` (``std_msgs/Float32MultiArray``: one observation of ``obs_dim``
  values, in the task's observation order; ``layout.dim`` may be empty or describe them).
  QoS: best effort, keep last 1, volatile, what sensor drivers publish with; a best-effort
  subscription also receives from reliable publishers, so any publisher matches;
* publishes ``action`` (``std_msgs/Float32MultiArray``, ``act_dim`` values already scaled to
  the policy file's action bounds and clipped to them; ``layout.dim[0]`` labelled ``action``)
  every ``1 / rate_hz`` seconds, on a timer: the robot's control rate, not the observations';
  QoS reliable, keep last 1, volatile (it matches reliable and best-effort subscriptions);
* never acts on a stale or malformed observation (:mod:`acpo_runtime.guard`): an observation
  older than ``deadline_s`` (by this node's steady clock, from its arrival), of the wrong
  length or layout, or with a non-finite value gives the safe action (``safe_action``:
  ``zeros`` or ``hold`` the last action); malformed ones are counted and logged;
* publishes its status on ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``, one status
  named after the node) every ``status_period`` and at once when the level changes: OK while
  acting, WARN while waiting for a first observation or past the deadline, ERROR while the
  newest observation is malformed; with the policy's task, algorithm and sha256 and counters;
* at shutdown publishes the safe action once (for ``zeros``: a last zero command).

Drivers that speak ``sensor_msgs/JointState`` (observations; ``observation_type``) or take
``geometry_msgs/Twist`` or ``sensor_msgs/JointState`` commands (``action_type``) are served by
:mod:`acpo_runtime.adapters`, with the same guard: a JointState that lacks a configured joint
is malformed.

Remap the topics to the robot's (``-r observation:=/robot/obs -r action:=/robot/cmd``).
"""

from __future__ import annotations

import array
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from acpo_msgs_py import params
from acpo_msgs_py.run import destroyed_on_error, run_node
from acpo_runtime import adapters
from acpo_runtime.adapters import ACTION_TYPES, JOINT_FIELDS, OBSERVATION_TYPES, Refusal
from acpo_runtime.guard import SAFE_ACTIONS, DeployCore
from acpo_runtime.policy import RuntimePolicy

#: Observations: what sensor drivers publish with (``rclpy.qos.qos_profile_sensor_data`` but
#: depth 1: only the newest observation is ever acted on).
OBSERVATION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
#: Actions: reliable (a reliable publisher serves reliable and best-effort subscriptions),
#: newest only.
ACTION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: ``/diagnostics``, as the stack's other nodes publish it.
STATUS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
LEVELS = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
}


def option(
    default: Any,
    help: str,
    *,
    low: float | None = None,
    high: float | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A documented field (the metadata keys of ``acpo_learner.config.option``, which
    ``acpo_msgs_py.params`` turns into parameter descriptors)."""
    return field(
        default=default, metadata={"help": help, "low": low, "high": high, "choices": choices}
    )


@dataclass(frozen=True)
class DeployConfig:
    """Parameters of the deployment node (read at start-up)."""

    policy_file: str = option("", "policy file to act with (acpo-export's output); required")
    rate_hz: float = option(
        50.0, "publish an action this many times per second (the robot's rate)", low=0.1, high=1e4
    )
    deadline_s: float = option(
        0.1,
        "act on an observation at most this many seconds after it arrived; later: safe action",
        low=1e-4,
        high=3600.0,
    )
    safe_action: str = option(
        "zeros",
        "action when there is no fresh valid observation: zeros (clipped to the bounds) or "
        "hold (the last action published)",
        choices=SAFE_ACTIONS,
    )
    status_period: float = option(
        1.0, "publish the status on /diagnostics every this many seconds", low=0.01, high=3600.0
    )
    observation_type: str = option(
        "float32_array",
        "message type of the observation topic: float32_array (std_msgs/Float32MultiArray) "
        "or joint_state (sensor_msgs/JointState, read by joint_names and observation_fields)",
        choices=OBSERVATION_TYPES,
    )
    joint_names: tuple[str, ...] = option(
        (), "joint_state observations: the joints read, in the policy's order"
    )
    observation_fields: tuple[str, ...] = option(
        ("position", "velocity"),
        "joint_state observations: the JointState arrays read, in order (each over joint_names)",
    )
    action_type: str = option(
        "float32_array",
        "message type of the action topic: float32_array, twist (geometry_msgs/Twist) or "
        "joint_state (sensor_msgs/JointState)",
        choices=ACTION_TYPES,
    )
    twist_fields: tuple[str, ...] = option(
        ("linear.x", "angular.z"), "twist actions: the Twist components the action fills, in order"
    )
    action_joint_names: tuple[str, ...] = option(
        (), "joint_state actions: the joints commanded, in order (empty: joint_names)"
    )
    action_field: str = option(
        "effort",
        "joint_state actions: the JointState array that holds the action",
        choices=JOINT_FIELDS,
    )

    def __post_init__(self) -> None:
        if not self.policy_file:
            raise ValueError("policy_file: give the policy file to act with (acpo-export)")
        for f in dataclasses.fields(self):
            value, meta = getattr(self, f.name), f.metadata
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{f.name}={value!r} is not a finite number")
            if meta["low"] is not None and value < meta["low"]:
                raise ValueError(f"{f.name}={value!r} is below its minimum {meta['low']}")
            if meta["high"] is not None and value > meta["high"]:
                raise ValueError(f"{f.name}={value!r} is above its maximum {meta['high']}")
            if meta["choices"] and value not in meta["choices"]:
                raise ValueError(f"{f.name}={value!r} is not one of {meta['choices']}")


class DeployNode(Node):
    """Acts with a policy file on plain observation/action topics (see the module doc)."""

    def __init__(self, name: str = "acpo_deploy", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        with destroyed_on_error(self):
            params.declare(self, DeployConfig)
            self.config = params.read(self, DeployConfig)
            self.policy = RuntimePolicy.load(self.config.policy_file)
            self.core = DeployCore(self.policy, self.config.deadline_s, self.config.safe_action)
            self._check_adapters()
            cfg = self.config
            action_class = {"twist": Twist, "joint_state": JointState}.get(
                cfg.action_type, Float32MultiArray
            )
            self.action_pub = self.create_publisher(action_class, "action", ACTION_QOS)
            self.status_pub = self.create_publisher(DiagnosticArray, "/diagnostics", STATUS_QOS)
            if cfg.observation_type == "joint_state":
                self.obs_sub = self.create_subscription(
                    JointState, "observation", self._on_joint_state, OBSERVATION_QOS
                )
            else:
                self.obs_sub = self.create_subscription(
                    Float32MultiArray, "observation", self._on_observation, OBSERVATION_QOS
                )
            self._action = action_class()
            act_dim = self.policy.act_dim
            if cfg.action_type == "float32_array":
                self._action.layout.dim = [
                    MultiArrayDimension(label="action", size=act_dim, stride=act_dim)
                ]
            self._level = ""
            self._policy_values = {f"policy/{k}": v for k, v in self.policy.describe().items()}
            self._policy_values["rate_hz"] = f"{self.config.rate_hz:g}"
            self.create_timer(1.0 / self.config.rate_hz, self._on_tick)
            self.create_timer(self.config.status_period, self._publish_status)
            described = ", ".join(f"{k} {v}" for k, v in self.policy.describe().items())
            self.get_logger().info(
                f"acting with {self.config.policy_file} ({described}) at "
                f"{self.config.rate_hz:g} Hz, deadline {self.config.deadline_s:g} s, "
                f"safe action {self.config.safe_action}"
            )

    def _check_adapters(self) -> None:
        """The message adapters' settings against the policy's dimensions (ValueError)."""
        cfg, policy = self.config, self.policy
        if cfg.observation_type == "joint_state":
            adapters.check_joint_observation(
                cfg.joint_names, cfg.observation_fields, policy.obs_dim
            )
        if cfg.action_type == "twist":
            adapters.check_twist_action(cfg.twist_fields, policy.act_dim)
        elif cfg.action_type == "joint_state":
            adapters.check_joint_action(self._action_joints, cfg.action_field, policy.act_dim)

    @property
    def _action_joints(self) -> tuple[str, ...]:
        return self.config.action_joint_names or self.config.joint_names

    # ------------------------------------------------------------------ callbacks
    def _on_observation(self, msg: Float32MultiArray) -> None:
        sizes = [d.size for d in msg.layout.dim]
        reason = self.core.offer(msg.data, time.monotonic(), sizes, msg.layout.data_offset)
        self._report(reason)

    def _on_joint_state(self, msg: JointState) -> None:
        cfg = self.config
        obs = adapters.joint_observation(msg, cfg.joint_names, cfg.observation_fields)
        if isinstance(obs, Refusal):
            self._report(self.core.refuse(*obs))
        else:
            self._report(self.core.offer(obs, time.monotonic()))

    def _report(self, reason: str) -> None:
        if reason:
            self.get_logger().error(
                f"observation rejected ({reason}); publishing the safe action",
                throttle_duration_sec=2.0,
            )

    def _on_tick(self) -> None:
        now = time.monotonic()
        self._publish_action(self.core.tick(now).action)
        if self.core.level(now) != self._level:  # say so at once, not at the next period
            self._publish_status()

    def _publish_action(self, action: np.ndarray) -> None:
        cfg, msg = self.config, self._action
        if cfg.action_type == "twist":
            adapters.fill_twist(msg, action, cfg.twist_fields)
        elif cfg.action_type == "joint_state":
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.name = list(self._action_joints)
            setattr(msg, cfg.action_field, [float(v) for v in action])
        else:
            data = array.array("f")
            data.frombytes(np.ascontiguousarray(action, np.float32).tobytes())
            msg.data = data
        self.action_pub.publish(msg)

    def _publish_status(self) -> None:
        status = self.core.status(time.monotonic())
        if status.level != self._level:  # (one call site per severity: rclpy insists)
            if status.level == "OK":
                self.get_logger().info(status.message)
            elif status.level == "WARN":
                self.get_logger().warning(status.message)
            else:
                self.get_logger().error(status.message)
            self._level = status.level
        values = {**self._policy_values, **status.values}
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status.append(
            DiagnosticStatus(
                level=LEVELS[status.level],
                name=self.get_fully_qualified_name(),
                message=status.message,
                hardware_id=self.policy.metadata.get("task", ""),
                values=[KeyValue(key=k, value=v) for k, v in values.items()],
            )
        )
        self.status_pub.publish(msg)

    def close(self) -> None:
        """Publish the safe action once (``run_node`` calls this before destroying the node),
        waiting up to 0.5 s for reliable subscribers to acknowledge it."""
        zeros = self.config.safe_action == "zeros"
        self._publish_action(self.core.zero if zeros else self.core.last_action)
        self.action_pub.wait_for_all_acked(Duration(seconds=0.5))  # reliable subscribers


def main(args: list[str] | None = None) -> int:
    return run_node(DeployNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
