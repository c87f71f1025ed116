"""The deployment node with real rclpy in-process (one ``Context`` per test; LOCALHOST
discovery and a per-run domain from tests/conftest.py; a random namespace per test).

Every wait is bounded and says what it waited for; nothing is timed.
"""

from __future__ import annotations

import secrets
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from acpo_runtime import RuntimePolicy
from acpo_runtime.deploy_node import DeployNode

WAIT_S = 30.0  # generous: the machine may be loaded; the waits end as soon as they can


class Probe:
    """The robot's side: publishes observations, records actions and the node's statuses."""

    def __init__(self, context: Context, namespace: str, node_name: str, reliable: bool):
        self.node = rclpy.create_node(f"probe_{secrets.token_hex(3)}", context=context)
        qos = QoSProfile(depth=10)
        if not reliable:  # a sensor driver's profile
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.obs_pub = self.node.create_publisher(Float32MultiArray, f"{namespace}/robot/obs", qos)
        self.actions: list[tuple[np.ndarray, Float32MultiArray]] = []
        self.statuses: list[DiagnosticStatus] = []
        self.node.create_subscription(
            Float32MultiArray, f"{namespace}/robot/cmd", self._on_action, QoSProfile(depth=100)
        )
        self.node.create_subscription(
            DiagnosticArray, "/diagnostics", self._on_status, QoSProfile(depth=100)
        )
        self.node_name = node_name

    def _on_action(self, msg: Float32MultiArray) -> None:
        self.actions.append((np.array(msg.data, np.float32), msg))

    def _on_status(self, msg: DiagnosticArray) -> None:
        self.statuses += [s for s in msg.status if s.name == self.node_name]

    def publish(self, values, sizes=()) -> None:
        msg = Float32MultiArray()
        msg.layout.dim = [MultiArrayDimension(label="obs", size=s, stride=s) for s in sizes]
        msg.data = [float(v) for v in values]
        self.obs_pub.publish(msg)


def spin_until(
    executor: SingleThreadedExecutor,
    predicate: Callable[[], bool],
    what: str,
    every: Callable[[], None] | None = None,
    timeout: float = WAIT_S,
) -> None:
    """Spin until ``predicate()``; call ``every()`` each round (e.g. publish an observation);
    fail after ``timeout`` seconds naming ``what`` was awaited."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if every is not None:
            every()
        executor.spin_once(timeout_sec=0.02)
        if predicate():
            return
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


def start(context: Context, policy_file: Path, reliable: bool, **overrides):
    namespace = f"/rt_{secrets.token_hex(4)}"
    values = {"policy_file": str(policy_file), "rate_hz": 50.0, "deadline_s": 0.5}
    values.update(overrides)
    node = DeployNode(
        namespace=namespace,
        context=context,
        parameter_overrides=[Parameter(k, value=v) for k, v in values.items()],
        cli_args=["--ros-args", "-r", "observation:=robot/obs", "-r", "action:=robot/cmd"],
    )
    probe = Probe(context, namespace, node.get_fully_qualified_name(), reliable)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe.node)
    return node, probe, executor


def close(node, probe, executor) -> None:
    executor.shutdown()
    probe.node.destroy_node()
    node.destroy_node()


def has_action(probe: Probe, expected: np.ndarray, start: int = 0) -> bool:
    return any(np.allclose(a, expected, rtol=1e-6, atol=1e-6) for a, _ in probe.actions[start:])


def has_status(probe: Probe, level: bytes, text: str, start: int = 0) -> bool:
    return any(s.level == level and text in s.message for s in probe.statuses[start:])


def observations(policy: RuntimePolicy, count: int) -> list[np.ndarray]:
    """Observations whose actions differ from each other and from the zero command."""
    rng = np.random.default_rng(0)
    found: list[np.ndarray] = []
    while len(found) < count:
        obs = (policy.obs_mean + rng.normal(0, 2, policy.obs_dim) / policy.obs_inv_std).astype(
            np.float32
        )
        action = policy.act(obs).astype(np.float32)
        others = [policy.act(o).astype(np.float32) for o in found] + [np.zeros(policy.act_dim)]
        if all(np.abs(action - other).max() > 1e-3 for other in others):
            found.append(obs)
    return found


def test_acts_on_observations_then_the_safe_action_after_the_deadline(
    context: Context, exported: Path
) -> None:
    """Actions equal the runtime's (scaled, float32), on a timer; once observations stop,
    after ``deadline_s`` the zero command and a WARN on /diagnostics; nothing else is
    published meanwhile. A reliable observation publisher is received too."""
    policy = RuntimePolicy.load(exported)
    (a,) = observations(policy, 1)
    expected = policy.act(a).astype(np.float32)
    node, probe, executor = start(context, exported, reliable=True)
    try:
        spin_until(
            executor, lambda: has_action(probe, expected), "the action of observation A",
            every=lambda: probe.publish(a),
        )  # fmt: skip
        _, msg = probe.actions[-1]
        assert [(d.label, d.size) for d in msg.layout.dim] == [("action", policy.act_dim)]
        spin_until(
            executor,
            lambda: has_status(probe, DiagnosticStatus.OK, "acting on observations"),
            "an OK status while acting",
            every=lambda: probe.publish(a),
        )
        mark = len(probe.actions)
        spin_until(
            executor,
            lambda: (
                has_action(probe, np.zeros(policy.act_dim), mark)
                and has_status(probe, DiagnosticStatus.WARN, "over the deadline")
            ),
            "the safe action and a WARN after the deadline",
        )
        zeros = np.zeros(policy.act_dim)
        for action, _ in probe.actions:  # the no-observation start, A's action, the safe one
            assert np.allclose(action, expected, atol=1e-6) or np.array_equal(action, zeros)
        counters = node.core.counters
        assert counters["safe_stale"] >= 1 and counters["actions_policy"] >= 1
        assert counters["obs_accepted"] == counters["obs_received"] >= 1
        warn = [s for s in probe.statuses if s.level == DiagnosticStatus.WARN][-1]
        values = {kv.key: kv.value for kv in warn.values}
        assert values["policy/task"] == "SafetyToyBudget-v0" and values["safe_action"] == "zeros"
        assert int(values["safe_stale"]) >= 1 and values["policy/sha256"] == policy.sha256
    finally:
        close(node, probe, executor)


def test_a_malformed_observation_gives_the_safe_action_and_is_never_acted_on(
    context: Context, exported: Path
) -> None:
    """Too long (its first obs_dim values are B's), then NaN: counted, an ERROR status, the
    safe action, and B's action never appears until B arrives intact. A best-effort (sensor
    QoS) observation publisher; at shutdown the node sends the zero command once more."""
    policy = RuntimePolicy.load(exported)
    a, b = observations(policy, 2)
    act_a, act_b = (policy.act(o).astype(np.float32) for o in (a, b))
    zeros = np.zeros(policy.act_dim)
    node, probe, executor = start(context, exported, reliable=False, deadline_s=60.0)
    counters = node.core.counters
    try:
        spin_until(
            executor, lambda: has_action(probe, act_a), "the action of observation A",
            every=lambda: probe.publish(a),
        )  # fmt: skip
        too_long = np.concatenate([b, [0.0]])
        mark = len(probe.actions)
        spin_until(
            executor,
            lambda: counters["obs_wrong_length"] >= 1 and has_action(probe, zeros, mark),
            "a wrong-length observation to be counted and answered with the safe action",
            every=lambda: probe.publish(too_long),
        )
        spin_until(
            executor,
            lambda: has_status(probe, DiagnosticStatus.ERROR, "wrong_length"),
            "an ERROR status naming the wrong length",
        )
        nan = b.copy()
        nan[0] = np.nan
        spin_until(
            executor,
            lambda: counters["obs_non_finite"] >= 1,
            "a non-finite observation to be counted",
            every=lambda: probe.publish(nan),
        )
        mark = len(probe.actions)
        spin_until(executor, lambda: len(probe.actions) >= mark + 3, "three more actions")
        assert all(np.array_equal(x, zeros) for x, _ in probe.actions[mark:])
        assert not has_action(probe, act_b), "acted on a malformed observation"
        assert all(np.isfinite(x).all() for x, _ in probe.actions)
        assert counters["safe_malformed"] >= 3
        spin_until(
            executor, lambda: has_action(probe, act_b), "the action of observation B, intact",
            every=lambda: probe.publish(b, sizes=(policy.obs_dim,)),
        )  # fmt: skip
        mark = len(probe.actions)
        node.close()
        spin_until(
            executor,
            lambda: any(np.array_equal(x, zeros) for x, _ in probe.actions[mark:]),
            "the zero command at shutdown",
        )
    finally:
        close(node, probe, executor)


def run_node_process(*ros_args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "acpo_runtime.deploy_node", "--ros-args", *ros_args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_bad_parameters_end_in_one_line(tmp_path: Path) -> None:
    """A missing or unreadable policy file, or an out-of-range parameter: exit status 2 and
    one line on stderr (no traceback), before anything is published."""
    for args, text in (
        ((), "policy_file"),
        (("-p", f"policy_file:={tmp_path / 'missing.safetensors'}"), "missing.safetensors"),
        (("-p", "policy_file:=x", "-p", "safe_action:=brake"), "safe_action"),
        (("-p", "policy_file:=x", "-p", "rate_hz:=0.0"), "rate_hz"),
    ):
        result = run_node_process(*args)
        assert result.returncode == 2, (args, result.stderr[-2000:])
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and text in lines[0], (args, result.stderr[-2000:])
