"""QoS profiles of the topic contract (``docs/architecture.md`` §3, ``docs/ros2.md`` §2.6).

Every publisher is RELIABLE (a reliable publisher also serves best-effort monitors, such as
``ros2 topic echo --qos-reliability best_effort``). The policy is latched: RELIABLE +
TRANSIENT_LOCAL + depth 1 on both sides, so a late-joining executor gets the newest policy.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from acpo_msgs_py.topics import TOPICS


def _reliable(depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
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
