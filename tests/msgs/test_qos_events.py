"""Lock-step endpoints without rclpy's default QoS-event handlers still report an incompatible
peer: ``incompatible_peers`` / ``qos_report`` poll the graph (real rclpy, one context)."""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray, String

from acpo_msgs_py.qos import STREAM, incompatible_peers, qos_report, quiet_events


@pytest.fixture
def node():
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("qos_probe", namespace="/acpo_qos_test", context=ctx)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def _wait_for(predicate, what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_an_incompatible_subscriber_is_named_and_a_compatible_one_is_not(node):
    pub = node.create_publisher(
        Float32MultiArray, "sim/observation", STREAM, event_callbacks=quiet_events(True)
    )
    # A monitor that asks for transient-local durability can never match a volatile writer;
    # a best-effort one can.
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    node.create_subscription(Float32MultiArray, "sim/observation", lambda m: None, best_effort)
    _wait_for(lambda: pub.get_subscription_count() == 1, "the compatible subscription")
    assert incompatible_peers(node, pub.topic_name, pub.qos_profile, publisher=True) == []
    assert qos_report(node, [(pub, True)]) == ""
    node.create_subscription(Float32MultiArray, "sim/observation", lambda m: None, latched)
    _wait_for(
        lambda: len(node.get_subscriptions_info_by_topic(pub.topic_name)) == 2,
        "the incompatible subscription in the graph",
    )
    peers = incompatible_peers(node, pub.topic_name, pub.qos_profile, publisher=True)
    assert len(peers) == 1 and "/acpo_qos_test/qos_probe" in peers[0]
    assert "volatile publisher and transient local subscription" in peers[0].lower()
    report = qos_report(node, [(pub, True)])
    assert report.startswith("incompatible QoS on /acpo_qos_test/sim/observation")


def test_the_subscription_side_names_an_incompatible_publisher(node):
    sub = node.create_subscription(
        Float32MultiArray,
        "executor/action",
        lambda m: None,
        STREAM,
        event_callbacks=quiet_events(False),
    )
    node.create_publisher(
        Float32MultiArray,
        "executor/action",
        QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
    )
    _wait_for(lambda: len(node.get_publishers_info_by_topic(sub.topic_name)) == 1, "the publisher")
    peers = incompatible_peers(node, sub.topic_name, sub.qos_profile, publisher=False)
    assert len(peers) == 1 and "best effort publisher" in peers[0].lower()


_WRITER = """
import rclpy, sys
from std_msgs.msg import String
from acpo_msgs_py.qos import qos_for
rclpy.init()
node = rclpy.create_node("dying_learner", namespace="/acpo_qos_test")
node.create_publisher(String, "learner/policy", qos_for("policy")).publish(String(data="v1"))
print("up", flush=True)
while True:
    rclpy.spin_once(node, timeout_sec=1.0)
"""


def test_a_killed_policy_writer_loses_liveliness_long_before_it_leaves_the_graph(node):
    """Why the policy profile carries a liveliness lease: after ``kill -9`` the writer stays in
    the graph for Fast DDS's participant lease (~20 s), but is reported not alive after
    ``POLICY_LEASE_S``: the sim node follows a restarted learner on that (docs/protocol.md)."""
    import subprocess
    import sys

    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.executors import SingleThreadedExecutor

    from acpo_msgs_py.qos import POLICY_LEASE_S, qos_for

    alive: list[int] = []
    got: list[str] = []
    sub = node.create_subscription(
        String,
        "learner/policy",
        lambda m: got.append(m.data),
        qos_for("policy", reader=True),
        event_callbacks=SubscriptionEventCallbacks(
            liveliness=lambda i: alive.append(i.alive_count)
        ),
    )
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    writer = subprocess.Popen([sys.executable, "-c", _WRITER], stdout=subprocess.PIPE, text=True)
    try:
        spin = lambda: executor.spin_once(timeout_sec=0.05)  # noqa: E731
        _wait_for(lambda: spin() or (got == ["v1"] and alive[-1:] == [1]), "the writer, alive")
    finally:
        writer.kill()
        writer.wait()
    _wait_for(lambda: spin() or alive[-1] == 0, "the killed writer's liveliness to lapse",
              timeout=10 * POLICY_LEASE_S)  # fmt: skip
    # The graph still lists it (its participant's lease is ~20 s): the publisher count alone
    # would keep a restarted learner waiting that long.
    assert sub.get_publisher_count() == 1
