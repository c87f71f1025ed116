"""Topic names and message types of the graph (``docs/architecture.md`` §3)."""

from __future__ import annotations

from typing import NamedTuple

DEFAULT_NAMESPACE = "/acpo"


class Topic(NamedTuple):
    """A topic relative to the stack's namespace, its stock message type, and who talks."""

    name: str
    msg_type: str
    direction: str
    qos: str  # a key of acpo_msgs_py.qos.PROFILES
    layout: str


TOPICS: dict[str, Topic] = {
    "observation": Topic(
        "sim/observation",
        "std_msgs/msg/Float32MultiArray",
        "sim -> executor",
        "stream",
        "[1 header, N env, obs_dim obs]",
    ),
    "action": Topic(
        "executor/action",
        "std_msgs/msg/Float32MultiArray",
        "executor -> sim",
        "stream",
        "[1 header, N env, act_dim+1 'action:A,logp:1']",
    ),
    "reward": Topic(
        "sim/reward",
        "std_msgs/msg/Float32MultiArray",
        "sim -> anyone",
        "inspection",
        "[1 header, N env]",
    ),
    "cost": Topic(
        "sim/cost",
        "std_msgs/msg/Float32MultiArray",
        "sim -> anyone",
        "inspection",
        "[1 header, N env, K cost]",
    ),
    "transitions": Topic(
        "sim/transitions",
        "std_msgs/msg/Float32MultiArray",
        "sim -> learner",
        "transitions",
        "[1 header, T step, N env, 'obs:D,next_obs:D,action:A,logp:1,reward:1,cost:K,"
        "terminated:1,truncated:1']",
    ),
    "episodes": Topic(
        "sim/episodes",
        "diagnostic_msgs/msg/DiagnosticArray",
        "sim -> anyone",
        "inspection",
        "one status 'acpo/episode' per episode: sim, env, policy, return, length, cost/<name>",
    ),
    "policy": Topic(
        "learner/policy",
        "std_msgs/msg/UInt8MultiArray",
        "learner -> executor, sim",
        "latched",
        "safetensors bytes; label 'acpo/2 kind=policy version=V format=safetensors sha256=H"
        " learner=L announce=n'",
    ),
    "metrics": Topic(
        "learner/metrics",
        "diagnostic_msgs/msg/DiagnosticArray",
        "learner -> anyone",
        "inspection",
        "one status 'acpo_learner/epoch' per epoch: every update() statistic",
    ),
    "image": Topic(
        "sim/image",
        "sensor_msgs/msg/Image",
        "sim -> anyone",
        "inspection",
        "env 0 rendered (rgb8), frame_id 'sim<id>/env0', every image_period s (off by default)",
    ),
    # Absolute, as ROS tools expect: every node of every namespace reports here.
    "diagnostics": Topic(
        "/diagnostics",
        "diagnostic_msgs/msg/DiagnosticArray",
        "every node -> anyone",
        "inspection",
        "one status per node and report: protocol state, what it waits for, counters",
    ),
}


def resolve(key: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """Fully qualified name of topic ``key`` in ``namespace`` (e.g. ``/acpo/sim/observation``);
    an absolute topic (``/diagnostics``) is the same in every namespace."""
    if not namespace.startswith("/"):
        raise ValueError(f"namespace must be absolute, got {namespace!r}")
    name = TOPICS[key].name
    return name if name.startswith("/") else f"{namespace.rstrip('/')}/{name}"
