"""Lock-step endpoints without rclpy's default QoS-event handlers still report an incompatible
peer: ``incompatible_peers`` / ``qos_report`` poll the graph (real rclpy, one context)."""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray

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
