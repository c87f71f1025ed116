"""Microseconds per lock-step round trip: LeanExecutor against rclpy's SingleThreadedExecutor.

Two nodes in one process exchange a ``Float32MultiArray`` of ``--floats`` values back and forth
(what the sim and the policy executor do once per vector step), on one executor; a third node
with parameter services stands for the learner's entities in the same wait set. The two
executors alternate, ``--reps`` times each, ``--seconds`` per timing, after a warm-up; the
minimum over repetitions is reported, and the ratio. Usage::

    taskset -c 0 python bench/executor_round_trip.py --reps 3
"""

from __future__ import annotations

import argparse
import array
import os
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(int(time.time()) % 90 + 5))

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray

from acpo_msgs_py.executor import LeanExecutor

EXECUTORS = {"lean": LeanExecutor, "rclpy": SingleThreadedExecutor}


def round_trip_us(executor_class: type, floats: int, seconds: float, extra_nodes: int) -> float:
    """Mean microseconds per round trip over ``seconds`` (after a 1 s warm-up)."""
    ctx = Context()
    rclpy.init(context=ctx)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    nodes = []
    try:
        sim = rclpy.create_node("sim", context=ctx, start_parameter_services=False)
        ex = rclpy.create_node("executor", context=ctx, start_parameter_services=False)
        nodes += [sim, ex]
        nodes += [rclpy.create_node(f"learner{i}", context=ctx) for i in range(extra_nodes)]
        obs_pub = sim.create_publisher(Float32MultiArray, "bench/observation", qos)
        act_pub = ex.create_publisher(Float32MultiArray, "bench/action", qos)
        payload = array.array("f", [0.5] * floats)
        count = [0]

        def on_observation(msg):
            act_pub.publish(Float32MultiArray(data=msg.data))

        def on_action(msg):
            count[0] += 1
            obs_pub.publish(Float32MultiArray(data=payload))

        ex.create_subscription(Float32MultiArray, "bench/observation", on_observation, qos)
        sim.create_subscription(Float32MultiArray, "bench/action", on_action, qos)
        executor = executor_class(context=ctx)
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + 30.0
        while obs_pub.get_subscription_count() == 0 or act_pub.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                raise RuntimeError("the two nodes did not match in 30 s")
            executor.spin_once(timeout_sec=0.1)
        obs_pub.publish(Float32MultiArray(data=payload))
        for window in (1.0, seconds):  # warm-up, then the timing
            count[0] = 0
            start = time.perf_counter()
            while time.perf_counter() - start < window:
                executor.spin_once(timeout_sec=1.0)
            elapsed = time.perf_counter() - start
        executor.shutdown()
        return elapsed / max(count[0], 1) * 1e6
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=ctx)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--floats", type=int, default=8 * 18 + 8 * 7, help="obs + action values")
    parser.add_argument("--extra-nodes", type=int, default=1, help="nodes with parameter services")
    args = parser.parse_args()
    times: dict[str, list[float]] = {name: [] for name in EXECUTORS}
    for _ in range(args.reps):
        for name, cls in EXECUTORS.items():
            times[name].append(round_trip_us(cls, args.floats, args.seconds, args.extra_nodes))
    print(f"{args.floats} floats per message, {args.extra_nodes} extra node(s), {args.reps} reps")
    print("| executor | µs per round trip (each rep) | min |")
    print("|---|---|---|")
    for name, values in times.items():
        each = ", ".join(f"{v:.0f}" for v in values)
        print(f"| {name} | {each} | {min(values):.0f} |")
    print(f"ratio rclpy / lean (min): {min(times['rclpy']) / min(times['lean']):.2f}")


if __name__ == "__main__":
    main()
