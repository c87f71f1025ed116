"""One side of a reliable lock-step ping-pong (``tests/ros/test_fastdds_profile.py``).

``python fastdds_pingpong.py ping|pong ROUND_TRIPS``: ``ping`` publishes serialized
``Float32MultiArray`` messages on ``ping`` and waits for each answer on ``pong``, ``ROUND_TRIPS``
times, then prints one JSON line: the round trips done, the QoS of its publisher as the ROS
graph reports it, and the context switches of each of its threads, by thread name (Fast DDS
names its event thread ``dds.ev.*``). ``pong`` answers until it is killed. Each waits at most
``DEADLINE`` s, and ``ping`` says what it waited for if that runs out.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np
import rclpy
from rclpy.context import Context
from std_msgs.msg import Float32MultiArray

from acpo_msgs_py import cdr
from acpo_msgs_py.executor import make_executor
from acpo_msgs_py.middleware import use_stack_profile
from acpo_msgs_py.qos import STREAM, quiet_events

DEADLINE = 60.0


def thread_switches() -> dict[str, int]:
    """Context switches (voluntary and not) of this process's threads, by name prefix."""
    out: dict[str, int] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            name = open(f"/proc/self/task/{tid}/comm").read().strip()
            status = open(f"/proc/self/task/{tid}/status").read().splitlines()
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
        key = ".".join(name.split(".")[:2])
        switches = sum(int(line.split()[1]) for line in status if "ctxt_switches" in line)
        out[key] = out.get(key, 0) + switches
    return out


def main() -> int:
    side, rounds = sys.argv[1], int(sys.argv[2])
    status = use_stack_profile()
    context = Context()
    rclpy.init(args=[], context=context)
    node = rclpy.create_node(f"pingpong_{side}", context=context)
    executor = make_executor(context)
    executor.add_node(node)
    out, into = ("ping", "pong") if side == "ping" else ("pong", "ping")
    pub = node.create_publisher(Float32MultiArray, out, STREAM, event_callbacks=quiet_events(True))
    payload = cdr.pack_float32_array([("env", 8, 136), ("obs", 17, 17)], np.zeros((8, 17)))
    done = {"n": 0, "start": None}

    def answer(msg) -> None:
        if side == "pong":
            pub.publish(payload)
            return
        done["n"] += 1
        if done["n"] == 100:  # after the warm-up: count from here
            done["start"] = thread_switches()
        if done["n"] < rounds + 100:
            pub.publish(payload)

    node.create_subscription(
        Float32MultiArray, into, answer, STREAM, raw=True, event_callbacks=quiet_events(False)
    )
    deadline = time.monotonic() + DEADLINE
    try:
        if side == "pong":
            while time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
            return 0
        while time.monotonic() < deadline and not (
            pub.get_subscription_count() and node.count_publishers(into)
        ):
            executor.spin_once(timeout_sec=0.05)
        pub.publish(payload)
        while time.monotonic() < deadline and done["n"] < rounds + 100:
            executor.spin_once(timeout_sec=0.1)
        if done["n"] < rounds + 100:
            print(
                f"ping: {done['n']} of {rounds + 100} answers within {DEADLINE} s", file=sys.stderr
            )
            return 1
        end = thread_switches()
        (info,) = node.get_publishers_info_by_topic(node.resolve_topic_name(out))
        qos = info.qos_profile
        print(json.dumps({
            "profile": status,
            "round_trips": rounds,
            "qos": [qos.reliability.name, qos.durability.name, qos.history.name, qos.depth],
            "switches": {k: end.get(k, 0) - done["start"].get(k, 0) for k in end},
        }))  # fmt: skip
        return 0
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


if __name__ == "__main__":
    sys.exit(main())
