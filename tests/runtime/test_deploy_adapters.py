"""The deployment node's message adapters: JointState observations, Twist and JointState
actions (acpo_runtime.adapters), alone and in the node with real rclpy in-process.

Known answers: the observation is the configured JointState fields of the configured joints,
looked up by name; the published command carries the runtime policy's action (the same
numbers as the Float32MultiArray path), and the safe action when a joint is missing.
"""

from __future__ import annotations

import secrets
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import Twist
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from test_deploy_node import observations, run_node_process, spin_until

from acpo_runtime import RuntimePolicy, adapters
from acpo_runtime.adapters import Refusal
from acpo_runtime.deploy_node import DeployNode


def joint_state(names, position=(), velocity=(), effort=()) -> JointState:
    msg = JointState()
    msg.name = list(names)
    msg.position, msg.velocity, msg.effort = list(position), list(velocity), list(effort)
    return msg


def test_joint_observation_reads_by_name_in_the_configured_order() -> None:
    msg = joint_state(["extra", "b", "a"], position=[9.0, 2.0, 1.0], velocity=[8.0, 20.0, 10.0])
    obs = adapters.joint_observation(msg, ["a", "b"], ["position", "velocity"])
    assert obs.tolist() == [1.0, 2.0, 10.0, 20.0]
    assert adapters.joint_observation(msg, ["b"], ["velocity"]).tolist() == [20.0]


def test_joint_observation_refuses_a_missing_joint_or_a_short_field() -> None:
    msg = joint_state(["a", "b"], position=[1.0, 2.0], velocity=[3.0])
    assert adapters.joint_observation(msg, ["a", "c"], ["position"]) == Refusal(
        "missing_joint", "no joint 'c' in the message"
    )
    refused = adapters.joint_observation(msg, ["a"], ["position", "velocity"])
    assert isinstance(refused, Refusal) and refused.reason == "wrong_length"


def test_twist_is_filled_in_order_and_the_rest_zeroed() -> None:
    msg = Twist()
    msg.linear.y = 5.0  # left over from an earlier command
    adapters.fill_twist(msg, np.array([0.5, -0.25]), ["linear.x", "angular.z"])
    assert (msg.linear.x, msg.linear.y, msg.angular.z) == (0.5, 0.0, -0.25)


@pytest.mark.parametrize(
    ("check", "args", "text"),
    [
        (adapters.check_joint_observation, ((), ["position"], 2), "joint_names"),
        (adapters.check_joint_observation, (["a"], ["torque"], 1), "observation_fields"),
        (adapters.check_joint_observation, (["a"], ["position"], 2), "the policy observes 2"),
        (adapters.check_joint_observation, (["a", "a"], ["position"], 2), "twice"),
        (adapters.check_twist_action, (["linear.x"], 2), "the policy acts on 2"),
        (adapters.check_twist_action, (["linear.w"], 1), "twist_fields"),
        (adapters.check_joint_action, (["a"], "effort", 2), "the policy acts on 2"),
        (adapters.check_joint_action, (["a"], "torque", 1), "action_field"),
    ],
)
def test_settings_that_do_not_fit_the_policy_are_refused(check, args, text) -> None:
    with pytest.raises(ValueError, match=text):
        check(*args)


# ------------------------------------------------------------------ in the node
def start(context: Context, exported: Path, **values):
    namespace = f"/ad_{secrets.token_hex(4)}"
    values = {"policy_file": str(exported), "rate_hz": 50.0, "deadline_s": 60.0, **values}
    node = DeployNode(
        namespace=namespace,
        context=context,
        parameter_overrides=[Parameter(k, value=v) for k, v in values.items()],
        cli_args=["--ros-args", "-r", "observation:=robot/joints", "-r", "action:=robot/cmd"],
    )
    probe = rclpy.create_node(f"probe_{secrets.token_hex(3)}", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe)
    return node, probe, executor, namespace


def test_joint_state_in_twist_out(context: Context, exported: Path) -> None:
    """The toy policy observes 2 values: one joint's position and velocity. Its action (2
    values) drives linear.x and angular.z; a JointState without the joint gives zeros."""
    policy = RuntimePolicy.load(exported)
    (obs,) = observations(policy, 1)
    expected = policy.act(obs)
    node, probe, executor, ns = start(
        context, exported, observation_type="joint_state", joint_names=["hip"],
        observation_fields=["position", "velocity"], action_type="twist",
        twist_fields=["linear.x", "angular.z"],
    )  # fmt: skip
    got: list[Twist] = []
    pub = probe.create_publisher(JointState, f"{ns}/robot/joints", QoSProfile(depth=10))
    probe.create_subscription(Twist, f"{ns}/robot/cmd", got.append, QoSProfile(depth=100))
    message = joint_state(["knee", "hip"], position=[7.0, obs[0]], velocity=[7.0, obs[1]])

    def acted() -> bool:
        return any(
            np.allclose([t.linear.x, t.angular.z], expected, atol=1e-6) and t.linear.y == 0.0
            for t in got
        )

    try:
        spin_until(
            executor, acted, "a Twist with the policy's action", every=lambda: pub.publish(message)
        )
        mark = len(got)
        spin_until(
            executor,
            lambda: (
                node.core.counters["obs_missing_joint"] >= 1
                and any(t.linear.x == 0.0 and t.angular.z == 0.0 for t in got[mark:])
            ),
            "a JointState without 'hip' to be refused and answered with zeros",
            every=lambda: pub.publish(joint_state(["knee"], [1.0], [1.0])),
        )
    finally:
        executor.shutdown()
        probe.destroy_node()
        node.destroy_node()


def test_joint_state_out(context: Context, exported: Path) -> None:
    """Float32MultiArray in, JointState efforts out for the named joints."""
    from std_msgs.msg import Float32MultiArray

    policy = RuntimePolicy.load(exported)
    (obs,) = observations(policy, 1)
    expected = policy.act(obs)
    node, probe, executor, ns = start(
        context, exported, action_type="joint_state", action_joint_names=["left", "right"],
        action_field="velocity",
    )  # fmt: skip
    got: list[JointState] = []
    pub = probe.create_publisher(Float32MultiArray, f"{ns}/robot/joints", QoSProfile(depth=10))
    probe.create_subscription(JointState, f"{ns}/robot/cmd", got.append, QoSProfile(depth=100))
    message = Float32MultiArray(data=[float(v) for v in obs])
    try:
        spin_until(
            executor,
            lambda: any(
                list(m.name) == ["left", "right"]
                and np.allclose(m.velocity, expected, atol=1e-6)
                and not m.effort
                for m in got
            ),
            "a JointState command with the policy's action as velocities",
            every=lambda: pub.publish(message),
        )
    finally:
        executor.shutdown()
        probe.destroy_node()
        node.destroy_node()


def test_adapter_settings_that_do_not_fit_end_in_one_line(exported: Path) -> None:
    result = run_node_process(
        "-p", f"policy_file:={exported}", "-p", "action_type:=twist",
        "-p", "twist_fields:=[linear.x]",
    )  # fmt: skip
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr[-2000:]
    assert "the policy acts on 2" in lines[0]
