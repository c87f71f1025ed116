"""QoS profiles of the topic contract (``docs/architecture.md`` §3, ``docs/ros2.md`` §2.6).

Every publisher is RELIABLE (a reliable publisher also serves best-effort monitors, such as
``ros2 topic echo --qos-reliability best_effort``). The policy is latched: RELIABLE +
TRANSIENT_LOCAL + depth 1 on both sides, so a late-joining executor gets the newest policy,
with AUTOMATIC liveliness and a short lease (:data:`POLICY_LEASE_S`), so that a sim learns
within seconds that a killed learner's writer is gone (docs/protocol.md, "Which policy").
"""

from __future__ import annotations

import time
from typing import Any

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from acpo_msgs_py.topics import TOPICS

#: Liveliness lease of the policy's writer, in seconds. A killed process's writer stays in the
#: ROS graph until Fast DDS's participant lease runs out (~20 s), but its liveliness is lost
#: after this lease (measured: 1.5 s after ``kill -9``), which is what lets a sim take a
#: restarted learner's policy at once instead of waiting out the old writer (the sim node's
#: liveliness callback). A reader requesting this lease matches only writers offering it or
#: shorter: ``ros2 topic echo`` (infinite request) still matches the learner.
POLICY_LEASE_S = 2.0


def _reliable(depth: int, latched: bool = False) -> QoSProfile:
    extra = {}
    if latched:
        extra = {
            "liveliness": LivelinessPolicy.AUTOMATIC,
            "liveliness_lease_duration": Duration(seconds=POLICY_LEASE_S),
        }
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        **extra,
    )


#: obs/action lock-step streams (at most one message in flight per sim; depth is headroom).
STREAM = _reliable(10)
#: transition chunks: a whole epoch may be queued while the learner is busy.
TRANSITIONS = _reliable(50)
#: inspection streams and per-epoch metrics.
INSPECTION = _reliable(10)
#: the latest policy, for late joiners (the publisher keeps exactly one).
LATCHED = _reliable(1, latched=True)
#: the policy subscription: transient-local too, but with room for a few samples, so that
#: a flood of rejected messages from another writer cannot evict the learner's one before it
#: is taken (the reader's KEEP_LAST history is shared by all writers of the topic).
LATCHED_READER = _reliable(10, latched=True)

PROFILES: dict[str, QoSProfile] = {
    "stream": STREAM,
    "transitions": TRANSITIONS,
    "inspection": INSPECTION,
    "latched": LATCHED,
}


def qos_for(key: str, reader: bool = False) -> QoSProfile:
    """The QoS profile of topic ``key`` of :data:`acpo_msgs_py.topics.TOPICS` (``reader``: for
    a subscription; only the latched policy differs, see :data:`LATCHED_READER`)."""
    profile = PROFILES[TOPICS[key].qos]
    return LATCHED_READER if reader and profile is LATCHED else profile


#: Topics of the lock-step exchange, crossed once or twice per vector step. Their endpoints are
#: created without rclpy's default QoS-event handlers (:func:`quiet_events`): each default
#: handler is a waitable that every spin adds to the wait set again, which cost more than the
#: exchange itself (``bench/RESULTS.md``). :func:`incompatible_peers` reports what those
#: handlers would have, from the node's status timer.
LOCKSTEP_TOPICS = ("observation", "action", "transitions")


def quiet_events(publisher: bool):
    """Event callbacks for a lock-step endpoint: none, not even rclpy's defaults."""
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    if publisher:
        return PublisherEventCallbacks(use_default_callbacks=False)
    return SubscriptionEventCallbacks(use_default_callbacks=False)


def incompatible_peers(node, topic: str, qos: QoSProfile, publisher: bool) -> list[str]:
    """The endpoints on ``topic`` whose QoS can never match ``qos`` (this node's publisher if
    ``publisher``, else its subscription), as ``'<node>: <reason>'``: what rclpy's default
    incompatible-QoS event would have logged, found by polling the graph."""
    from rclpy.qos import QoSCompatibility, qos_check_compatible

    writers = node.get_publishers_info_by_topic(topic)
    readers = node.get_subscriptions_info_by_topic(topic)
    # Compare like with like: this endpoint's QoS as the graph reports it (a profile built in
    # Python leaves deadline and liveliness unset, the graph has them resolved).
    mine = [
        i.qos_profile
        for i in (writers if publisher else readers)
        if i.node_name == node.get_name() and i.node_namespace == node.get_namespace()
    ]
    qos = mine[0] if mine else qos
    peers = readers if publisher else writers
    found = []
    for info in peers:
        offered, requested = (qos, info.qos_profile) if publisher else (info.qos_profile, qos)
        level, reason = qos_check_compatible(offered, requested)
        if level == QoSCompatibility.ERROR:
            name = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
            found.append(f"{name}: {reason.strip()}")
    return sorted(found)


#: Seconds a publisher's matched-reader count is reused (:class:`ReaderCount`): the most a
#: reader that joins waits for its first message of a per-step topic.
READER_COUNT_PERIOD = 0.1


class ReaderCount:
    """How many subscriptions ``publisher`` has matched, asked of rcl at most every
    :data:`READER_COUNT_PERIOD` s. A per-step publish that asks each time (to skip topics
    no one reads) spends ~5 us per question, a tenth of the sim's exchange."""

    __slots__ = ("_count", "_due", "publisher")

    def __init__(self, publisher: Any) -> None:
        self.publisher = publisher
        self._count = 0
        self._due = 0

    def __call__(self) -> int:
        now = time.monotonic_ns()
        if now >= self._due:
            self._count = self.publisher.get_subscription_count()
            self._due = now + int(READER_COUNT_PERIOD * 1e9)
        return self._count


def qos_report(node, endpoints) -> str:
    """'' or one line naming every peer whose QoS cannot match one of ``endpoints``
    (``(publisher or subscription, is_publisher)`` pairs of ``node``)."""
    parts = []
    for endpoint, publisher in endpoints:
        peers = incompatible_peers(node, endpoint.topic_name, endpoint.qos_profile, publisher)
        if peers:
            parts.append(f"incompatible QoS on {endpoint.topic_name}: {'; '.join(peers)}")
    return " | ".join(parts)
