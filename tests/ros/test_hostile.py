"""Hostile input against the composed graph (docs/protocol.md, "Hostile input"): well-formed
forgeries mid-run change nothing; mismatched settings stop the run with an ERROR that names
both values, on the log and on /diagnostics, where the watchdogs report their waits too.

In-process (one ``Context`` per test, real rclpy); the forger is its own node on its own
executor thread and reacts to the live graph (it copies headers it sees), so its messages
land in the middle of an epoch.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from test_graph import assert_same_run, run_config, small_config

from acpo_learner.nodes.learner_node import LearnerNode
from acpo_learner.nodes.policy_executor import PolicyExecutor
from acpo_learner.nodes.stack import node_parameters, run_stack
from acpo_learner.runner import train
from acpo_msgs_py import TOPICS, codec, resolve
from acpo_msgs_py.qos import qos_for
from acpo_msgs_py.run import bring_up
from safe_sim_bridge.lockstep import new_incarnation
from safe_sim_bridge.sim_node import SimNode


class Forger:
    """Once the sim is 30 steps into epoch 1, publishes one of each forgery: valid policies
    (sha256 and safetensors right, settings right) for a far-future version, for the current
    version with other weights, and for the next version mid-rollout, each from a made-up
    learner incarnation; one with the wrong seed; an observation under the live header with
    another env count, and one with other data."""

    def __init__(self, node, namespace: str) -> None:
        self.node, self.sent, self.policy = node, [], None
        self.pubs = {
            key: node.create_publisher(
                codec.message_class(TOPICS[key].msg_type), resolve(key, namespace), qos_for(key)
            )
            for key in ("observation", "policy")
        }
        for key, callback in (("observation", self._on_obs), ("policy", self._on_policy)):
            node.create_subscription(
                codec.message_class(TOPICS[key].msg_type),
                resolve(key, namespace),
                callback,
                qos_for(key, reader=True),
            )

    def _on_policy(self, msg) -> None:
        decoded = codec.decode_policy(msg)
        if self.policy is None or decoded.version > self.policy.version:
            self.policy = decoded

    def _forged_policy(self, version: int, scale: float = 1.0, **meta: str):
        p = self.policy
        tensors = {k: (v * scale if k != "obs_inv_std" else v) for k, v in p.tensors.items()}
        return codec.encode_policy(
            tensors, version, {**p.metadata, **meta}, learner=new_incarnation()
        )

    def _on_obs(self, msg) -> None:
        header, obs = codec.decode_observation(msg)
        if self.sent or header.policy != 1 or header.step < 30 or self.policy is None:
            return
        ids = {k: getattr(header, k) for k in ("learner", "sha", "attempt", "node")}
        args = (header.seq, header.policy, header.sim, header.step)
        forgeries = [
            ("policy", "far-future version", self._forged_policy(10**6)),
            ("policy", "same version, other weights", self._forged_policy(1, scale=1.5)),
            ("policy", "next version mid-rollout", self._forged_policy(2, scale=0.5)),
            ("policy", "wrong seed", self._forged_policy(2, **{"run/seed": "99"})),
            ("observation", "other env count", codec.encode_observation(
                np.zeros((3, obs.shape[1])), *args, **ids)),
            ("observation", "other data", codec.encode_observation(obs + 1.0, *args, **ids)),
        ]  # fmt: skip
        for key, name, forged in forgeries:
            self.pubs[key].publish(forged)
            self.sent.append(name)


def _spin_in_thread(node, ctx):
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    return executor, thread


def test_forged_policies_and_observations_mid_epoch_change_nothing(tmp_path, context):
    cfg = small_config(steps_per_epoch=400, total_steps=1200)
    offline = train(run_config(tmp_path / "offline", num_envs=2), cfg)
    node = rclpy.create_node("forger", context=context)
    forger = Forger(node, "/forged")
    executor, thread = _spin_in_thread(node, context)
    try:
        graph = run_stack(
            run_config(tmp_path / "graph", num_envs=2), cfg, "/forged", context, timeout_sec=180
        )
    finally:
        executor.shutdown()
        thread.join(timeout=5)
        node.destroy_node()
    assert len(forger.sent) == 6, forger.sent
    assert_same_run(offline, graph, tmp_path / "offline", tmp_path / "graph")


class Probe:
    """Collects every node status on /diagnostics."""

    def __init__(self, node) -> None:
        self.statuses: list[codec.NodeStatus] = []
        node.create_subscription(
            codec.message_class(TOPICS["diagnostics"].msg_type),
            TOPICS["diagnostics"].name,
            lambda msg: self.statuses.extend(codec.decode_status(msg)),
            qos_for("diagnostics"),
        )

    def find(self, level: str, name_end: str, text: str) -> codec.NodeStatus | None:
        for s in self.statuses:
            if s.level == level and s.name.endswith(name_end) and text in s.message:
                return s
        return None


def _spin_until(executor, predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        if predicate():
            return
    pytest.fail(f"waited {timeout:.0f} s for {what}")


@pytest.mark.parametrize(
    ("node", "override", "expected"),
    [
        ("sim", ("seed", 4), "seed: this sim has 4, the learner 3"),
        ("sim", ("num_envs", 4), "num_envs: this sim steps 4 (x 1 sims = 4), the learner trains"),
        (
            "executor",
            ("steps_per_epoch", 600),
            "steps_per_epoch: this executor has 600 (x 1 sims = 600), the learner 400",
        ),
    ],
)
def test_a_settings_mismatch_is_an_error_naming_both_values_and_nothing_trains(
    tmp_path,
    context,
    node,
    override,
    expected,
):
    ns = f"/mismatch_{node}_{override[0]}"
    run = run_config(tmp_path / "run", num_envs=2)
    overrides = node_parameters(run, small_config(steps_per_epoch=400, total_steps=1200))
    timing = [Parameter("peer_timeout", value=1.0), Parameter("status_period", value=0.2)]
    overrides = {k: [*v, *timing] for k, v in overrides.items()}
    key, value = override
    overrides[node] = [p for p in overrides[node] if p.name != key] + [Parameter(key, value=value)]
    kwargs = {"namespace": ns, "context": context}
    learner = LearnerNode(parameter_overrides=overrides["learner"], **kwargs)
    nodes = [
        learner,
        PolicyExecutor(parameter_overrides=overrides["executor"], **kwargs),
        SimNode(parameter_overrides=overrides["sim"], **kwargs),
    ]
    bring_up(learner)
    bring_up(nodes[2])  # a mismatch is found after configure, on the first message
    probe_node = rclpy.create_node("probe", context=context)
    probe = Probe(probe_node)
    executor = SingleThreadedExecutor(context=context)
    for n in [*nodes, probe_node]:
        executor.add_node(n)
    try:
        role = {"sim": "sim_node", "executor": "policy_executor"}[node]
        _spin_until(
            executor,
            lambda: probe.find("ERROR", f"{ns}/{role}", expected) is not None,
            60,
            f"an ERROR status from {role} saying {expected!r}",
        )
        # The learner's watchdog says what it waits for, and no data was trained on.
        _spin_until(
            executor,
            lambda: probe.find("WARN", f"{ns}/acpo_learner", "for transitions of epoch 0"),
            60,
            "the learner's WARN: waited for transitions",
        )
        assert learner.counters["chunks_accepted"] == 0 and learner.session.algo.epoch == 0
    finally:
        learner.close()
        for n in [*nodes, probe_node]:
            n.destroy_node()


def test_the_sim_reports_its_wait_and_a_second_policy_publisher(tmp_path, context):
    """No executor: the sim's status turns WARN after peer_timeout, saying it waits for an
    action; a second node publishing policies is named."""
    ns = "/lonely"
    run = run_config(tmp_path / "run", num_envs=2)
    overrides = node_parameters(run, small_config(steps_per_epoch=400, total_steps=400))
    timing = [Parameter("peer_timeout", value=1.0), Parameter("status_period", value=0.2)]
    kwargs = {"namespace": ns, "context": context}
    learner = LearnerNode(parameter_overrides=[*overrides["learner"], *timing], **kwargs)
    sim = SimNode(parameter_overrides=[*overrides["sim"], *timing], **kwargs)
    assert bring_up(learner) and bring_up(sim)
    other = rclpy.create_node("impostor", namespace=ns, context=context)
    other.create_publisher(
        codec.message_class(TOPICS["policy"].msg_type), TOPICS["policy"].name, qos_for("policy")
    )
    probe_node = rclpy.create_node("probe", context=context)
    probe = Probe(probe_node)
    executor = SingleThreadedExecutor(context=context)
    for n in (learner, sim, other, probe_node):
        executor.add_node(n)
    try:
        _spin_until(
            executor,
            lambda: probe.find("WARN", f"{ns}/sim_node", "for an action for seq 0") is not None,
            60,
            "the sim's WARN: waited for an action",
        )
        _spin_until(
            executor,
            lambda: probe.find("WARN", f"{ns}/sim_node", f"{ns}/impostor") is not None,
            60,
            "the sim naming the second policy publisher",
        )
    finally:
        learner.close()
        for n in (learner, sim, other, probe_node):
            n.destroy_node()
