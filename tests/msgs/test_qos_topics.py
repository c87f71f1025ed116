"""QoS profiles and the topic table against the contract (architecture.md §3, ros2.md §2.6)."""

from __future__ import annotations

import importlib
import re

import pytest
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSCompatibility,
    QoSProfile,
    ReliabilityPolicy,
    qos_check_compatible,
    qos_profile_sensor_data,
)

from acpo_msgs_py import TOPICS, resolve
from acpo_msgs_py.qos import INSPECTION, LATCHED, PROFILES, STREAM, TRANSITIONS, qos_for

#: the table of architecture.md §3: topic key -> (minimum depth, transient_local)
CONTRACT = {
    "observation": (10, False),
    "action": (10, False),
    "reward": (1, False),
    "cost": (1, False),
    "transitions": (50, False),
    "episodes": (1, False),
    "policy": (1, True),
    "metrics": (10, False),
}


def test_every_contract_topic_is_in_the_table():
    assert set(CONTRACT) <= set(TOPICS)


@pytest.mark.parametrize("key", sorted(TOPICS))
def test_topic_has_a_known_qos_key_and_profile(key):
    topic = TOPICS[key]
    assert topic.qos in PROFILES, f"{key}: unknown qos key {topic.qos!r}"
    assert qos_for(key) is PROFILES[topic.qos]


@pytest.mark.parametrize("key", sorted(TOPICS))
def test_topic_type_is_an_importable_pkg_msg_type(key):
    msg_type = TOPICS[key].msg_type
    match = re.fullmatch(r"([a-z][a-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)", msg_type)
    assert match, f"{key}: {msg_type!r} is not of the form pkg/msg/Type"
    package, name = match.groups()
    cls = getattr(importlib.import_module(f"{package}.msg"), name)
    assert cls.__name__ == name
    cls()  # the type support loads


@pytest.mark.parametrize("key", sorted(set(TOPICS) - {"diagnostics"}))
def test_topic_names_are_relative_and_resolve_under_the_namespace(key):
    name = TOPICS[key].name
    assert not name.startswith("/") and re.fullmatch(r"[a-z][a-z0-9_]*(/[a-z][a-z0-9_]*)*", name)
    assert resolve(key) == f"/acpo/{name}"
    assert resolve(key, "/robot_2") == f"/robot_2/{name}"


def test_diagnostics_is_the_ros_wide_topic_in_every_namespace():
    """Node status goes to ``/diagnostics`` (the ROS convention), whatever the namespace."""
    assert TOPICS["diagnostics"].name == "/diagnostics"
    assert TOPICS["diagnostics"].msg_type == "diagnostic_msgs/msg/DiagnosticArray"
    assert resolve("diagnostics") == resolve("diagnostics", "/robot_2") == "/diagnostics"


def test_topic_names_are_unique():
    names = [t.name for t in TOPICS.values()]
    assert len(names) == len(set(names))


@pytest.mark.parametrize("key", sorted(TOPICS))
def test_profiles_follow_the_contract_table(key):
    profile = qos_for(key)
    assert isinstance(profile, QoSProfile)
    assert profile.reliability == ReliabilityPolicy.RELIABLE, key
    assert profile.history == HistoryPolicy.KEEP_LAST, key
    min_depth, latched = CONTRACT.get(key, (1, False))
    if latched:
        assert profile.durability == DurabilityPolicy.TRANSIENT_LOCAL, key
        assert profile.depth == 1, key
    else:
        assert profile.durability == DurabilityPolicy.VOLATILE, key
        assert profile.depth >= min_depth, key


def test_named_profiles():
    assert TOPICS["policy"].qos == "latched" and qos_for("policy") is LATCHED
    assert TOPICS["transitions"].qos == "transitions" and qos_for("transitions") is TRANSITIONS
    assert qos_for("observation") is STREAM and qos_for("action") is STREAM
    assert qos_for("metrics") is INSPECTION
    assert (LATCHED.depth, LATCHED.durability) == (1, DurabilityPolicy.TRANSIENT_LOCAL)
    assert TRANSITIONS.depth >= 50 and STREAM.depth >= 10 and INSPECTION.depth >= 10
    for name, profile in PROFILES.items():
        assert profile.reliability == ReliabilityPolicy.RELIABLE, name
        if profile is not LATCHED:
            assert profile.durability == DurabilityPolicy.VOLATILE, name


def _compatible(publisher: QoSProfile, subscription: QoSProfile) -> bool:
    compatibility, _ = qos_check_compatible(publisher, subscription)
    return compatibility != QoSCompatibility.ERROR


@pytest.mark.parametrize("key", sorted(TOPICS))
def test_profiles_match_themselves_and_best_effort_monitors(key):
    """Both sides use the same profile; a best-effort monitor (``ros2 topic echo
    --qos-reliability best_effort``) is served by every reliable publisher (ros2.md §2.6)."""
    profile = qos_for(key)
    assert _compatible(profile, profile)
    assert _compatible(profile, qos_profile_sensor_data)


def test_a_latched_subscription_needs_the_latched_publisher():
    """A transient-local subscription does not match a volatile publisher (ros2.md §2.6)."""
    assert not _compatible(STREAM, LATCHED)
    assert _compatible(LATCHED, STREAM)
