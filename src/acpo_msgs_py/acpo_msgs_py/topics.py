"""Topic names and message types of the graph (``docs/architecture.md`` §3)."""

from __future__ import annotations

from typing import NamedTuple

DEFAULT_NAMESPACE = "/acpo"


class Topic(NamedTuple):
    """A topic relative to the stack's namespace, its stock message type, and who talks."""

    name: str
    msg_type: str
    direction: str


TOPICS: dict[str, Topic] = {
    "observation": Topic("sim/observation", "std_msgs/msg/Float32MultiArray", "sim -> executor"),
    "action": Topic("executor/action", "std_msgs/msg/Float32MultiArray", "executor -> sim"),
    "reward": Topic("sim/reward", "std_msgs/msg/Float32MultiArray", "sim -> anyone"),
    "cost": Topic("sim/cost", "std_msgs/msg/Float32MultiArray", "sim -> anyone"),
    "transitions": Topic("sim/transitions", "std_msgs/msg/Float32MultiArray", "sim -> learner"),
    "episodes": Topic("sim/episodes", "diagnostic_msgs/msg/DiagnosticArray", "sim -> anyone"),
    "policy": Topic("learner/policy", "std_msgs/msg/UInt8MultiArray", "learner -> executor"),
    "metrics": Topic(
        "learner/metrics", "diagnostic_msgs/msg/DiagnosticArray", "learner -> anyone"
    ),
}


def resolve(key: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """Fully qualified name of topic ``key`` in ``namespace`` (e.g. ``/acpo/sim/observation``)."""
    if not namespace.startswith("/"):
        raise ValueError(f"namespace must be absolute, got {namespace!r}")
    return f"{namespace.rstrip('/')}/{TOPICS[key].name}"
