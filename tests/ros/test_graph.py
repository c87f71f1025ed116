"""The composed ROS 2 graph against the offline runner, the topic contract, and rogue input.

Real rclpy (Fast DDS from the Jazzy wheels), one ``Context`` per test, discovery limited to
localhost (``tests/conftest.py``). The equivalence test is the proof of architecture.md §3's
promise: same seed and configuration ⇒ the same training run, so the graph loses, duplicates,
reorders and mixes nothing.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import itertools
import threading
from collections.abc import Iterator

import numpy as np
import pytest
import rclpy
from lifecycle_msgs.msg import Transition
from rclpy.executors import SingleThreadedExecutor
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, UInt8MultiArray

from acpo_learner.algos import ACPOConfig
from acpo_learner.core import checkpoint
from acpo_learner.nodes.learner_node import LearnerNode
from acpo_learner.nodes.policy_executor import PolicyExecutor
from acpo_learner.nodes.stack import node_parameters, run_stack
from acpo_learner.runner import RunConfig, latest_checkpoint, read_metrics, strip_timing, train
from acpo_msgs_py import TOPICS, codec, resolve
from acpo_msgs_py.qos import qos_for
from acpo_msgs_py.run import bring_up

TASK = "SafetyHalfCheetahVelocity-v1"


def small_config(**overrides) -> ACPOConfig:
    values = {"steps_per_epoch": 800, "total_steps": 1600, "update_iters": 3, "batch_size": 100}
    return ACPOConfig(**{**values, **overrides})


def run_config(run_dir, **overrides) -> RunConfig:
    values = {"task": TASK, "num_envs": 4, "seed": 3, "progress": False, "tensorboard": False}
    return RunConfig(run_dir=str(run_dir), **{**values, **overrides})


def without_ros_counters(record: dict) -> dict:
    return {k: v for k, v in strip_timing(record).items() if not k.startswith("ros/")}


def final_tensors(run_dir) -> dict:
    state, _ = checkpoint.load(latest_checkpoint(run_dir))
    return {k: v for k, v in _flatten(state["core"]).items() if hasattr(v, "numpy")}


def _flatten(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def assert_same_run(offline: list[dict], graph: list[dict], dir_a, dir_b) -> None:
    assert [r["epoch"] for r in graph] == [r["epoch"] for r in offline]
    for a, b in zip(offline, graph, strict=True):
        a, b = strip_timing(a), without_ros_counters(b)
        assert a.keys() == b.keys()
        for key in a:
            assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-5, nan_ok=True), key
    ta, tb = final_tensors(dir_a), final_tensors(dir_b)
    assert ta.keys() == tb.keys() and ta
    for key in ta:
        np.testing.assert_allclose(tb[key].numpy(), ta[key].numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("in_process", [True, False], ids=["in-process", "through-dds"])
def test_composed_graph_reproduces_the_offline_runner(tmp_path, context, monkeypatch, in_process):
    cfg = small_config()
    offline = train(run_config(tmp_path / "offline"), cfg)
    sent: collections.Counter[str] = collections.Counter()
    real = Publisher.publish
    monkeypatch.setattr(
        Publisher, "publish", lambda self, msg: sent.update([self.topic_name]) or real(self, msg)
    )
    graph = run_stack(
        run_config(tmp_path / "graph"), cfg, "/eq", context, timeout_sec=120, in_process=in_process
    )
    assert_same_run(offline, graph, tmp_path / "offline", tmp_path / "graph")
    # Linked in-process, the lock-step pair sends nothing through DDS (no other reader).
    lockstep = sent["/eq/sim/observation"] + sent["/eq/executor/action"]
    assert (lockstep == 0) if in_process else (lockstep >= 2 * 400)
    assert sent["/eq/sim/transitions"] >= 2 and sent["/eq/learner/policy"] >= 2
    last = graph[-1]
    assert last["ros/chunks_accepted"] == 2  # 200 vector steps per epoch, chunks of 250
    rejected = [k for k in last if k.startswith("ros/chunks_") and k != "ros/chunks_accepted"]
    assert rejected and all(last[k] == 0 for k in rejected)
    # The run directory is the offline runner's: same metrics file, resumable checkpoints.
    assert [r["epoch"] for r in read_metrics(tmp_path / "graph")] == [1, 2]
    assert offline[-1]["policy/behaviour_logp_gap"] < 1e-5


@contextlib.contextmanager
def spinning_beside(node, context) -> Iterator[None]:
    """``node`` on an executor thread of its own for the block, then destroyed."""
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield
    finally:
        executor.shutdown()
        thread.join(timeout=5)
        node.destroy_node()


class SimPauser:
    """Reads ``sim/observation`` (a reader outside the linked pair) and, at step 100 of
    epoch 1, pauses the sim through its lifecycle service for half a second, as a lifecycle
    manager would: deactivate, then activate."""

    def __init__(self, node, namespace: str) -> None:
        from lifecycle_msgs.srv import ChangeState

        self.node, self.steps, self.results = node, [], []
        self.counters: dict[str, dict[str, str]] = {}  # the last status of each node
        self.client = node.create_client(ChangeState, f"{namespace}/sim_node/change_state")
        self.request = ChangeState.Request
        node.create_subscription(
            codec.message_class(TOPICS["diagnostics"].msg_type),
            TOPICS["diagnostics"].name,
            lambda msg: self.counters.update(
                {s.name.rsplit("/", 1)[-1]: s.values for s in codec.decode_status(msg)}
            ),
            qos_for("diagnostics"),
        )
        # A reader of every step, spun by a thread of the stack's process: on a loaded machine
        # (CI beside two training runs) it lagged more than the stream's depth of 10 behind and
        # its history dropped 5 steps in a row. What this checks is that every step goes out to
        # DDS, not how fast a starved reader takes, so its history holds a whole run.
        everything = copy.copy(qos_for("observation"))
        everything.depth = 4096
        node.create_subscription(
            codec.message_class(TOPICS["observation"].msg_type),
            resolve("observation", namespace),
            self._on_observation,
            everything,
        )

    def _on_observation(self, msg) -> None:
        header, _ = codec.decode_observation(msg)
        self.steps.append((header.policy, header.step))
        if header.policy == 1 and header.step >= 100 and not self.results:
            self.results.append("pausing")
            self._change(Transition.TRANSITION_DEACTIVATE, then=self._resume)

    def _resume(self) -> None:
        self.node.create_timer(0.5, self._activate_once)

    def _activate_once(self) -> None:
        if len(self.results) == 2:
            self._change(Transition.TRANSITION_ACTIVATE, then=lambda: None)

    def _change(self, transition_id: int, then) -> None:
        request = self.request()
        request.transition.id = transition_id

        def done(future) -> None:
            self.results.append(future.result().success)
            then()

        self.client.call_async(request).add_done_callback(done)


def test_a_lifecycle_pause_of_the_linked_sim_with_a_reader_changes_nothing(tmp_path, context):
    """The linked pair with an outside reader (its messages go to DDS too, and their copies
    back to the linked subscriptions are dropped) and a sim paused mid-epoch by its lifecycle
    service: the run is the offline runner's, and the reader saw every step once."""
    cfg = small_config(steps_per_epoch=4000, total_steps=8000, update_iters=1)
    offline = train(run_config(tmp_path / "offline"), cfg)
    node = rclpy.create_node("pauser", context=context)
    pauser = SimPauser(node, "/pause")
    with spinning_beside(node, context):
        graph = run_stack(run_config(tmp_path / "graph"), cfg, "/pause", context, timeout_sec=180)
    assert pauser.results == ["pausing", True, True]  # deactivated, then activated
    assert_same_run(offline, graph, tmp_path / "offline", tmp_path / "graph")
    every = [(v, s) for v in range(2) for s in range(1000)]
    assert sorted(set(pauser.steps)) == every  # a re-sent observation may repeat one
    # Each message reached its linked subscription once: DDS's copies were dropped, not
    # answered again (the executor) or refused as stale (the sim).
    sim, acting = pauser.counters["sim_node"], pauser.counters["policy_executor"]
    assert int(sim["actions_stale"]) == 0 and int(acting["actions_resent"]) <= 1
    assert int(acting["obs_stale"]) == int(acting["obs_conflict"]) == 0, acting
    assert int(acting["actions_published"]) > 1000


class Rogue:
    """Publishes garbage on every input topic of the graph, from its own node."""

    def __init__(self, node, namespace: str) -> None:
        self.node = node
        self.pubs = {
            key: node.create_publisher(
                codec.message_class(TOPICS[key].msg_type), resolve(key, namespace), qos_for(key)
            )
            for key in ("observation", "action", "transitions", "policy")
        }
        self.rng = np.random.default_rng(0)
        self.sent = 0
        self.kinds = itertools.cycle(range(6))
        # 50 Hz on each topic: garbage of every kind all through the run, at a rate that a
        # loaded single core still drains (at 200 Hz the depth-10 reader queues of a starved
        # executor stayed full of garbage, and evicted every real message before its take).
        node.create_timer(0.02, self.publish)

    def _array(self, kind: int) -> Float32MultiArray:
        msg = Float32MultiArray()
        if kind == 0:  # no layout at all
            msg.data = self.rng.standard_normal(17).astype(np.float32)
        elif kind == 1:  # a near-valid header of the wrong schema version
            label = "acpo/9 kind=observation seq=0 policy=0 sim=0 step=0"
            msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=3)]
            msg.data = [1.0, 2.0, 3.0]
        elif kind == 2:  # valid-looking observation full of NaN
            msg = codec.encode_observation(np.full((4, 17), np.nan), 0, 0)
        elif kind == 3:  # an action with a sequence number the sim never issued
            msg = codec.encode_action(np.zeros((4, 6)), np.zeros(4), 10**9, 0)
        elif kind == 4:  # a transition chunk claiming a future policy version
            z = np.zeros((1, 4))
            msg = codec.encode_transitions(
                np.zeros((1, 4, 17)),
                np.zeros((1, 4, 17)),
                np.zeros((1, 4, 6)),
                z,
                z,
                np.zeros((1, 4, 1)),
                z,
                z,
                seq=0,
                policy=10**6,
            )
        else:  # random labels
            msg.layout.dim = [MultiArrayDimension(label="\x00garbage", size=7, stride=1)]
        return msg

    def publish(self) -> None:
        kind = next(self.kinds)
        for key, pub in self.pubs.items():
            if key == "policy":
                msg = UInt8MultiArray()
                msg.data = self.rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
                if kind % 2:
                    digest = "0" * 64
                    label = f"acpo/2 kind=policy version=99 format=safetensors sha256={digest}"
                    msg.layout.dim = [MultiArrayDimension(label=label, size=64, stride=64)]
                pub.publish(msg)
            else:
                pub.publish(self._array(kind))
        self.sent += 1


def test_rogue_publisher_changes_nothing(tmp_path, context):
    cfg = small_config()
    offline = train(run_config(tmp_path / "offline"), cfg)
    rogue_node = rclpy.create_node("rogue", context=context)
    rogue = Rogue(rogue_node, "/rogue_ns")
    with spinning_beside(rogue_node, context):  # the rogue's timer, beside the stack
        graph = run_stack(
            run_config(tmp_path / "graph"), cfg, "/rogue_ns", context, timeout_sec=180
        )
    assert rogue.sent > 10
    assert_same_run(offline, graph, tmp_path / "offline", tmp_path / "graph")
    counted = sum(
        v for k, v in graph[-1].items() if k.startswith("ros/chunks_") and "acc" not in k
    )
    assert counted > 0  # the learner saw, counted and dropped the rogue chunks


def _spin_until(executor, predicate, timeout: float = 20.0) -> bool:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        if predicate():
            return True
    return False


def _learner_sim_and_probe(tmp_path, context, ns: str):
    """A learner and a sim brought up in ``ns`` (no executor yet), and a plain probe node."""
    from safe_sim_bridge.sim_node import SimNode

    run = run_config(tmp_path / "run")
    overrides = node_parameters(run, small_config())
    learner = LearnerNode(parameter_overrides=overrides["learner"], namespace=ns, context=context)
    sim = SimNode(namespace=ns, context=context, parameter_overrides=overrides["sim"])
    assert bring_up(learner) and bring_up(sim)
    probe = rclpy.create_node("probe", context=context)
    return run, overrides, learner, sim, probe


def test_topics_types_and_qos_match_the_contract_and_late_joiners_get_the_policy(
    tmp_path, context
):
    ns = "/contract"
    _, overrides, learner, sim, probe = _learner_sim_and_probe(tmp_path, context, ns)
    executor = SingleThreadedExecutor(context=context)
    for node in (learner, sim, probe):
        executor.add_node(node)
    try:
        # The sim received the latched policy and issued its first observation.
        assert _spin_until(executor, lambda: sim.sim is not None and sim.sim.version == 0)
        expected_pub = {
            "observation": "sim",
            "transitions": "sim",
            "episodes": "sim",
            "reward": "sim",
            "cost": "sim",
            "policy": "learner",
            "metrics": "learner",
        }

        def endpoints_ready() -> bool:
            return all(
                probe.get_publishers_info_by_topic(resolve(key, ns)) for key in expected_pub
            )

        assert _spin_until(executor, endpoints_ready)
        for key, topic in TOPICS.items():
            infos = probe.get_publishers_info_by_topic(resolve(key, ns))
            infos += probe.get_subscriptions_info_by_topic(resolve(key, ns))
            if key == "action":  # no executor yet: only the sim's subscription
                assert [i.node_name for i in infos] == ["sim_node"]
            for info in infos:
                assert info.topic_type == topic.msg_type, key
                assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE, key
                want = qos_for(key).durability
                assert info.qos_profile.durability == want, key
        policy_qos = qos_for("policy")
        assert policy_qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and policy_qos.depth == 1

        # A late-joining executor gets the latched policy and acts on the waiting observation.
        late = PolicyExecutor(
            namespace=ns, context=context, parameter_overrides=overrides["executor"]
        )
        executor.add_node(late)
        assert _spin_until(executor, lambda: late.version == 0)
        assert _spin_until(executor, lambda: sim.sim.counters["actions_applied"] > 3)
        assert late.counters["policies_rejected"] == 0
        executor.remove_node(late)
        late.destroy_node()
    finally:
        learner.close()
        for node in (learner, sim, probe):
            node.destroy_node()


def test_services_answer_while_the_learner_updates(tmp_path, context):
    # The update runs on the learner's own thread: its lifecycle service answers meanwhile.
    from lifecycle_msgs.srv import GetState

    run = run_config(tmp_path / "svc", num_envs=2)
    cfg = small_config(steps_per_epoch=200, total_steps=200, update_iters=40, target_kl=1e9)
    overrides = node_parameters(run, cfg)
    from safe_sim_bridge.sim_node import SimNode

    learner = LearnerNode(
        parameter_overrides=overrides["learner"], namespace="/svc", context=context
    )
    nodes = [
        learner,
        PolicyExecutor(
            parameter_overrides=overrides["executor"], namespace="/svc", context=context
        ),
        SimNode(parameter_overrides=overrides["sim"], namespace="/svc", context=context),
    ]
    assert bring_up(nodes[0]) and bring_up(nodes[2])
    probe = rclpy.create_node("probe", context=context)
    client = probe.create_client(GetState, "/svc/acpo_learner/get_state")
    answers = []

    def poll() -> None:
        if learner.session is not None and learner.session.updating and not answers:
            future = client.call_async(GetState.Request())
            future.add_done_callback(lambda f: answers.append(learner.session.updating))

    probe.create_timer(0.002, poll)
    executor = SingleThreadedExecutor(context=context)
    for node in [*nodes, probe]:
        executor.add_node(node)
    try:
        executor.spin_until_future_complete(learner.done, timeout_sec=120)
        assert learner.done.done()
        assert answers and answers[0], "no lifecycle answer arrived during the update"
    finally:
        learner.close()
        for node in [*nodes, probe]:
            node.destroy_node()


def test_a_bad_parameter_leaves_the_nodes_unconfigured_without_crashing(tmp_path, context):
    from rclpy.parameter import Parameter

    from acpo_learner.nodes.stack import ConfigureError
    from safe_sim_bridge.sim_node import SimNode

    bad = [Parameter("task", value="NoSuchTask-v0")]
    sim = SimNode(namespace="/bad", context=context, parameter_overrides=bad)
    learner = LearnerNode(
        namespace="/bad",
        context=context,
        parameter_overrides=[*bad, Parameter("run_dir", value=str(tmp_path / "bad"))],
    )
    try:
        assert sim.sim is None and learner.session is None  # nodes never start themselves
        assert not bring_up(sim) and not bring_up(learner)  # the bad task: configure fails
        assert sim.sim is None and learner.session is None
    finally:
        sim.destroy_node()
        learner.destroy_node()
    with pytest.raises(ConfigureError):
        run_stack(
            run_config(tmp_path / "r", task="NoSuchTask-v0"), small_config(), "/bad2", context
        )


def test_two_sims_feed_one_learner(tmp_path, context):
    from rclpy.parameter import Parameter

    from safe_sim_bridge.sim_node import SimNode

    run = run_config(tmp_path / "two", num_envs=4)
    cfg = small_config(steps_per_epoch=400, total_steps=800)
    overrides = node_parameters(run, cfg)
    learner = LearnerNode(
        namespace="/ms",
        context=context,
        parameter_overrides=[*overrides["learner"], Parameter("num_sims", value=2)],
    )
    remaps = ["--ros-args", "-r", "sim/transitions:=/ms/sim/transitions"]
    remaps += ["-r", "learner/policy:=/ms/learner/policy"]
    nodes = [learner]
    for i in range(2):
        per_sim = {"num_envs": 2, "steps_per_epoch": 200, "sim_id": i}
        sim_params = [p for p in overrides["sim"] if p.name not in per_sim]
        sim_params += [Parameter(k, value=v) for k, v in per_sim.items()]
        exec_params = [Parameter("steps_per_epoch", value=200), Parameter("sim_id", value=i)]
        ns = f"/ms/sim_{i}"
        nodes.append(
            SimNode(namespace=ns, context=context, parameter_overrides=sim_params, cli_args=remaps)
        )
        nodes.append(
            PolicyExecutor(
                namespace=ns, context=context, parameter_overrides=exec_params, cli_args=remaps
            )
        )
    for node in nodes:
        if hasattr(node, "trigger_configure"):  # the lifecycle nodes: learner and sims
            assert bring_up(node)
    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    try:
        executor.spin_until_future_complete(learner.done, timeout_sec=120)
        assert learner.done.done()
        records = learner.records
        assert [r["epoch"] for r in records] == [1, 2]
        assert records[-1]["ros/chunks_accepted"] == 4  # one chunk per sim and epoch
        assert records[-1]["ros/chunks_wrong_sim"] == 0
        # Each executor acted with the learner's policy, on its own sampling stream.
        assert all(r["policy/behaviour_logp_gap"] < 1e-5 for r in records)
        # Sim 1's envs are reset as envs 2 and 3 of one 4-env vector would be.
        from safe_sim_bridge.vector import VectorEnv

        whole = VectorEnv(TASK, 4, seed=run.seed).reset_epoch(0)
        np.testing.assert_array_equal(nodes[3].sim.env.reset_epoch(0), whole[2:])
    finally:
        learner.close()
        for node in nodes:
            node.destroy_node()


def test_learner_cleanup_then_configure_again_trains_to_the_end(tmp_path, context):
    """Lifecycle the ROS way (issue 14): configure → activate → deactivate → cleanup →
    configure → activate trains to the end, with the offline runner's metrics and tensors,
    and cleanup leaves none of the learner's entities behind (none doubled after configure)."""
    from rclpy.parameter import Parameter

    from safe_sim_bridge.sim_node import SimNode

    cfg = small_config(total_steps=2400)
    offline = train(run_config(tmp_path / "offline"), cfg)
    overrides = node_parameters(run_config(tmp_path / "graph"), cfg)
    manual = [p for p in overrides["learner"] if p.name != "autostart"]
    manual.append(Parameter("autostart", value=False))
    kwargs = {"namespace": "/lc", "context": context}
    learner = LearnerNode(parameter_overrides=manual, **kwargs)
    nodes = [
        learner,
        PolicyExecutor(parameter_overrides=overrides["executor"], **kwargs),
        SimNode(parameter_overrides=overrides["sim"], **kwargs),
    ]
    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)

    def endpoints() -> tuple[int, int]:
        info = learner.get_publisher_names_and_types_by_node(learner.get_name(), "/lc")
        subs = learner.get_subscriber_names_and_types_by_node(learner.get_name(), "/lc")
        return len([n for n, _ in info if n.startswith("/lc/")]), len(subs)

    try:
        assert bring_up(nodes[2])  # the sim; the learner is driven by hand below
        assert learner.session is None
        bare = endpoints()  # the lifecycle node's own (transition_event)
        learner.trigger_configure()
        learner.trigger_activate()
        configured = endpoints()
        assert configured == (bare[0] + 2, bare[1] + 1)  # policy, metrics; transitions
        assert _spin_until(executor, lambda: len(learner.records) >= 1, 120)
        learner.trigger_deactivate()
        learner.trigger_cleanup()
        assert learner.session is None
        assert _spin_until(executor, lambda: endpoints() == bare, 20), endpoints()
        learner.trigger_configure()
        learner.trigger_activate()
        assert _spin_until(executor, lambda: endpoints() == configured, 20), endpoints()
        assert _spin_until(executor, lambda: learner.done.done(), 240), learner.records
    finally:
        learner.close()
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
    got = read_metrics(tmp_path / "graph")
    assert_same_run(offline, got, tmp_path / "offline", tmp_path / "graph")


def test_per_step_reward_and_cost_reach_a_reader(tmp_path, context):
    """The sim publishes sim/reward and sim/cost only while a reader is matched (they are
    volatile: no one else would get them). A reader that joins gets one message per vector
    step from then on, in order, with the step's seq, and the run is what it would be."""
    ns = "/inspect"
    run, overrides, learner, sim, probe = _learner_sim_and_probe(tmp_path, context, ns)
    got: dict[str, list] = {"reward": [], "cost": []}
    for key in got:
        probe.create_subscription(
            codec.message_class(TOPICS[key].msg_type),
            resolve(key, ns),
            got[key].append,
            qos_for(key),
        )
    executor = SingleThreadedExecutor(context=context)
    acting = PolicyExecutor(
        namespace=ns, context=context, parameter_overrides=overrides["executor"]
    )
    try:
        for node in (learner, sim, probe):
            executor.add_node(node)
        pub = sim._pubs["reward"]
        assert _spin_until(executor, lambda: pub.get_subscription_count() > 0)
        executor.add_node(acting)
        assert _spin_until(executor, lambda: len(got["reward"]) >= 50 and len(got["cost"]) >= 50)
        rewards = [codec.decode_reward(m, run.num_envs) for m in got["reward"]]
        costs = [codec.decode_cost(m, run.num_envs) for m in got["cost"]]
        seqs = [h.seq for h, _ in rewards]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert [h.seq for h, _ in costs][: len(seqs)] == seqs[: len(costs)]
        assert all(r.shape == (run.num_envs,) for _, r in rewards)
        assert all(c.shape[0] == run.num_envs for _, c in costs)
    finally:
        learner.close()
        executor.remove_node(acting)
        for node in (acting, learner, sim, probe):
            node.destroy_node()
