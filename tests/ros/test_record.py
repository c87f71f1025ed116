"""Recording (acpo_learner/cli/record.py): ``acpo-stack --record`` and ``acpo-record``.

A small composed stack trains with the recorder on its executor (``run_stack(record=...)``,
once for the module); the bag is read back with an independent reader, ``mcap`` and
``mcap-ros2-support``'s CDR decoder (the recorder writes with ``rosbags``), and checked against
what the run produced: the rosbag2 layout, schemas and channels, message counts, and decoded
contents (metrics against the learner's records, policies against the checkpoints, every
observation, action and transition against each other). The run with recording on still equals
the offline runner's. The console script runs in a subprocess beside a stack in this process
(same ``ROS_DOMAIN_ID``, LOCALHOST discovery: tests/conftest.py). Deadlines are generous;
nothing is asserted about how long anything takes.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.context import Context
from std_msgs.msg import String
from test_graph import _flatten, assert_same_run, run_config, small_config

from acpo_learner.core import checkpoint
from acpo_learner.nodes.stack import record_path, run_stack
from acpo_learner.runner import train
from acpo_msgs_py import TOPICS, codec, resolve
from acpo_msgs_py.qos import LATCHED

mcap_reader = pytest.importorskip("mcap.reader")
mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")

NAMESPACE = f"/record_{os.getpid()}"
SCRIPT = Path(sys.executable).parent / "acpo-record"
EPOCHS = 2
VECTOR_STEPS = 800 // 4  # steps_per_epoch / num_envs of small_config and run_config
RECORDED_KEYS = ("observation", "action", "transitions", "policy", "metrics", "diagnostics")


# ------------------------------------------------------------------ reading a bag back
def to_rclpy(obj: Any, cls: type) -> Any:
    """A message decoded by mcap_ros2 (its own dynamic classes) as the rclpy message ``cls``,
    so that the project's codecs can check it."""
    msg = cls()
    for field, kind in cls.get_fields_and_field_types().items():
        value = getattr(obj, field)
        inner = kind[len("sequence<") : -1] if kind.startswith("sequence<") else None
        if "/" in kind:
            target = inner or kind
            package, name = target.split("/")
            sub = getattr(importlib.import_module(f"{package}.msg"), name)
            value = [to_rclpy(v, sub) for v in value] if inner else to_rclpy(value, sub)
        elif inner == "float":
            value = np.asarray(value, np.float32)
        elif inner in ("uint8", "octet"):
            value = bytes(value)
        elif kind in ("octet", "byte") and isinstance(value, int):
            value = bytes([value])
        setattr(msg, field, value)
    return msg


class Bag:
    """A recorded bag as the mcap library reads it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        files = sorted(p.name for p in path.iterdir())
        assert files == [f"{path.name}_0.mcap", "metadata.yaml"], files  # rosbag2's layout
        self.metadata = yaml.safe_load((path / "metadata.yaml").read_text())
        with open(path / f"{path.name}_0.mcap", "rb") as f:
            reader = mcap_reader.make_reader(
                f, decoder_factories=[mcap_ros2_decoder.DecoderFactory()]
            )
            self.header = reader.get_header()
            self.summary = reader.get_summary()
            self.messages: dict[str, list[tuple[int, Any]]] = {}
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
                self.messages.setdefault(channel.topic, []).append((message.log_time, decoded))

    def decoded(self, topic: str, type_name: str) -> list[Any]:
        cls = codec.message_class(type_name)
        return [to_rclpy(m, cls) for _, m in self.messages.get(topic, [])]


def recorded_run(base: Path, namespace: str, **kwargs: Any) -> tuple:
    """A small composed run with recording on, in its own context: (records, run dir, bag,
    recorder's counts); ``kwargs`` go to ``run_stack``."""
    ctx = Context()
    rclpy.init(context=ctx)
    counts: dict[str, int] = {}
    try:
        records = run_stack(
            run_config(base / "run"),
            small_config(),
            namespace,
            ctx,
            timeout_sec=300,
            record=base / "run" / "bag",
            recorded=counts,
            **kwargs,
        )
    finally:
        rclpy.shutdown(context=ctx)
    return records, base / "run", Bag(base / "run" / "bag"), counts


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One small run with recording on: (records, run dir, bag, recorder's counts)."""
    return recorded_run(tmp_path_factory.mktemp("record"), NAMESPACE)


def test_recording_does_not_change_the_run(recorded, tmp_path):
    records, run_dir, bag, _ = recorded
    offline = train(run_config(tmp_path / "offline"), small_config())
    assert_same_run(offline, records, tmp_path / "offline", run_dir)
    assert sum(len(v) for v in bag.messages.values()) > 2 * EPOCHS * VECTOR_STEPS


def test_bag_is_an_mcap_rosbag2_with_schemas_channels_and_metadata(recorded):
    _, _, bag, counts = recorded
    assert bag.header.profile == "ros2"
    schemas = {s.id: s for s in bag.summary.schemas.values()}
    by_name = {s.name: s for s in schemas.values()}
    for type_name in (
        "std_msgs/msg/Float32MultiArray",
        "std_msgs/msg/UInt8MultiArray",
        "diagnostic_msgs/msg/DiagnosticArray",
    ):
        assert by_name[type_name].encoding == "ros2msg"
    # The full definition, dependencies included (what Foxglove and rosbag2 decode with).
    text = by_name["diagnostic_msgs/msg/DiagnosticArray"].data.decode()
    for dependency in ("MSG: std_msgs/Header", "MSG: diagnostic_msgs/DiagnosticStatus"):
        assert dependency in text
    assert "MSG: diagnostic_msgs/KeyValue" in text and "builtin_interfaces/Time" in text
    channels = {c.topic: c for c in bag.summary.channels.values()}
    for key in RECORDED_KEYS:
        name = resolve(key, NAMESPACE)
        channel = channels[name]
        assert channel.message_encoding == "cdr"
        assert schemas[channel.schema_id].name == TOPICS[key].msg_type
        offered = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert offered and offered[0]["reliability"] == "reliable"
        durability = "transient_local" if key == "policy" else "volatile"
        assert offered[0]["durability"] == durability, name
    # metadata.yaml: rosbag2's fields, each topic with its type and count, all consistent
    info = bag.metadata["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == [f"{bag.path.name}_0.mcap"]
    topics = {
        t["topic_metadata"]["name"]: (t["topic_metadata"]["type"], t["message_count"])
        for t in info["topics_with_message_count"]
    }
    assert set(topics) == set(channels)
    stats = bag.summary.statistics.channel_message_counts
    for name, channel in channels.items():
        assert topics[name] == (schemas[channel.schema_id].name, stats[channel.id]), name
        assert counts[name] == stats[channel.id] == len(bag.messages[name]), name
        assert topics[name][0] == next(
            t["topic_metadata"]["type"]
            for t in info["topics_with_message_count"]
            if t["topic_metadata"]["name"] == name
        )
    assert info["message_count"] == sum(stats.values())
    policy_meta = next(
        t["topic_metadata"]
        for t in info["topics_with_message_count"]
        if t["topic_metadata"]["name"] == resolve("policy", NAMESPACE)
    )
    (profile,) = policy_meta["offered_qos_profiles"]
    assert (profile["history"], profile["depth"], profile["durability"]) == (
        "keep_last",
        1,
        "transient_local",
    )
    assert policy_meta["type_description_hash"].startswith("RIHS01_")
    # log times are the receive times, in the run's time span
    stamps = [t for messages in bag.messages.values() for t, _ in messages]
    start = info["starting_time"]["nanoseconds_since_epoch"]
    assert min(stamps) == start and max(stamps) == start + info["duration"]["nanoseconds"]


def test_recorded_contents_are_what_the_run_produced(recorded):
    records, run_dir, bag, _ = recorded
    ns = NAMESPACE
    # metrics: exactly one message per epoch, equal to the learner's records
    metrics = [
        codec.decode_metrics(m)
        for m in bag.decoded(resolve("metrics", ns), TOPICS["metrics"].msg_type)
    ]
    assert [m.epoch for m in metrics] == [r["epoch"] for r in records] == [1, 2]
    for m, record in zip(metrics, records, strict=True):
        expected = {k: v for k, v in record.items() if k != "epoch"}
        assert m.values.keys() == expected.keys()
        for key, value in expected.items():
            assert m.values[key] == pytest.approx(value, rel=1e-12, nan_ok=True), key

    # policies: every version the learner published, sha256 intact, the one of epoch 1
    # equal to the actor of that epoch's checkpoint
    policies = {}
    for msg in bag.decoded(resolve("policy", ns), TOPICS["policy"].msg_type):
        policy = codec.decode_policy(msg)  # verifies the payload's sha256
        assert hashlib.sha256(bytes(msg.data)).hexdigest() == policy.sha256
        policies[policy.version] = policy
    assert sorted(policies) == list(range(EPOCHS))  # the last epoch publishes none
    state, _ = checkpoint.load(run_dir / "checkpoints" / "epoch_000001")
    actor = {k: v for k, v in _flatten(state["core"]).items() if k.startswith("actor.")}
    tensors = policies[1].tensors
    assert actor and {k for k in tensors if k.startswith("actor.")} == set(actor)
    for key, value in actor.items():
        np.testing.assert_array_equal(tensors[key], value.numpy(), err_msg=key)
    assert policies[1].metadata["task"] == run_config(run_dir).task
    shas = {v: codec.sha_key(p.sha256) for v, p in policies.items()}

    # observations: every vector step of every epoch (re-sends repeat one), checksums intact,
    # each stamped with the policy it was produced under
    observations: dict[tuple[int, int], np.ndarray] = {}
    raw = bag.decoded(resolve("observation", ns), TOPICS["observation"].msg_type)
    for msg in raw:
        header, obs = codec.decode_observation(msg, 4, 17)  # checks the crc of the data
        assert header.sha == shas[header.policy]
        key = (header.policy, header.step)
        if key in observations:
            np.testing.assert_array_equal(observations[key], obs)
        observations[key] = obs
    assert len(raw) >= EPOCHS * VECTOR_STEPS
    assert sorted(observations) == [(v, s) for v in range(EPOCHS) for s in range(VECTOR_STEPS)]

    # actions: one per observation
    actions: dict[tuple[int, int], np.ndarray] = {}
    for msg in bag.decoded(resolve("action", ns), TOPICS["action"].msg_type):
        header, action, logp = codec.decode_action(msg, 4, 6)
        actions[(header.policy, header.step)] = np.concatenate([action, logp[:, None]], 1)
    assert sorted(actions) == sorted(observations)

    # transitions: each epoch's steps once, with the observations and actions recorded above
    steps: Counter = Counter()
    seen = set()
    for msg in bag.decoded(resolve("transitions", ns), TOPICS["transitions"].msg_type):
        chunk = codec.decode_transitions(msg, 4, 17, 6, 1)
        key = (chunk.header.policy, chunk.header.seq)
        if key in seen:  # a re-send
            continue
        seen.add(key)
        for t in range(chunk.obs.shape[0]):
            step = (chunk.header.policy, chunk.header.step + t)
            np.testing.assert_array_equal(chunk.obs[t], observations[step])
            np.testing.assert_array_equal(chunk.action[t], actions[step][:, :6])
            np.testing.assert_array_equal(chunk.logp[t], actions[step][:, 6])
            steps[chunk.header.policy] += 1
    assert steps == {v: VECTOR_STEPS for v in range(EPOCHS)}

    # /diagnostics: the stack's nodes report there
    names = {
        s.name
        for m in bag.decoded(TOPICS["diagnostics"].name, TOPICS["diagnostics"].msg_type)
        for s in m.status
    }
    assert any(n.startswith(ns + "/") for n in names)


def test_record_flag_values(tmp_path):
    assert record_path(None, str(tmp_path)) is None
    assert record_path("false", str(tmp_path)) is None
    assert record_path("some/bag", str(tmp_path)) == Path("some/bag")
    auto = record_path("true", str(tmp_path))
    assert auto.parent == tmp_path / "bags" and auto.name.startswith("rosbag2_")


# ------------------------------------------------------------------ the console script
def command(*args: str) -> list[str]:
    if SCRIPT.exists():
        return [str(SCRIPT), *args]
    return [sys.executable, "-m", "acpo_learner.cli.record", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


def test_console_script_records_a_stack_and_finalises_the_bag_on_ctrl_c(tmp_path):
    ns = f"/record_cli_{os.getpid()}"
    out = tmp_path / "cli_bag"
    proc = subprocess.Popen(
        command("-o", str(out), "--namespace", ns, "--timeout", "300"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
        start_new_session=True,
    )
    try:
        first = proc.stderr.readline()  # said once the wait has lasted a second
        assert first.startswith(f"acpo-record: waiting for topics in namespace {ns}")
        ctx = Context()
        rclpy.init(context=ctx)
        probe = None
        try:
            # A latched topic of the namespace starts the recorder; the stack trains once the
            # recorder's subscriptions show in the graph. The beacon stays up until the
            # recorder has matched it, so one message of this process is surely recorded.
            probe = rclpy.create_node("probe", context=ctx)
            beacon = probe.create_publisher(String, f"{ns}/beacon", LATCHED)
            beacon.publish(String(data="beacon"))
            deadline = time.monotonic() + 120
            wanted = [resolve(key, ns) for key in ("metrics", "observation", "policy")]
            while not all(probe.get_subscriptions_info_by_topic(name) for name in wanted):
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.1)
            records = run_stack(run_config(tmp_path / "run"), small_config(), ns, ctx, 300)
            while beacon.get_subscription_count() < 1:
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.1)
            time.sleep(1.0)  # matched: the latched sample is on its way
        finally:
            if probe is not None:
                probe.destroy_node()
            rclpy.shutdown(context=ctx)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert f"to {out}" in err
    bag = Bag(out)
    metrics = [
        codec.decode_metrics(m)
        for m in bag.decoded(resolve("metrics", ns), TOPICS["metrics"].msg_type)
    ]
    assert [r["epoch"] for r in records] == [1, 2]
    # A recorder in another process misses what the stack publishes before DDS has matched
    # its new publishers with the recorder's subscriptions (as `ros2 bag record` would); in
    # CI's private network namespace that was the whole 2-epoch run's metrics and
    # observations, and on a loaded machine once even every policy (the learner's writer
    # was gone before the match). Whatever was recorded must be the run's; the beacon,
    # latched and kept until matched, is always there. The in-process recorder (the tests
    # above) gets every message.
    by_epoch = {r["epoch"]: r for r in records}
    for m in metrics:
        assert m.values["episode/return"] == by_epoch[m.epoch]["episode/return"]
    policy_topic = resolve("policy", ns)
    for policy in bag.decoded(policy_topic, TOPICS["policy"].msg_type):
        assert codec.decode_policy(policy).version in (0, 1, 2)
    assert [m.data for _, m in bag.messages.get(f"{ns}/beacon", [])] == ["beacon"]


def test_console_script_bad_input_is_one_line(tmp_path):
    existing = tmp_path / "exists"
    existing.mkdir()
    done = subprocess.run(
        command("-o", str(existing), "--timeout", "1"),
        capture_output=True,
        text=True,
        env=_env(),
        timeout=120,
        check=False,
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "exists already" in done.stderr
    done = subprocess.run(
        command("--namespace", "relative"), capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2 and done.stderr.startswith("acpo-record: error: argument")
    ns = f"/record_nothing_{os.getpid()}"
    done = subprocess.run(
        command("-o", str(tmp_path / "none"), "--namespace", ns, "--timeout", "1"),
        capture_output=True,
        text=True,
        env=_env(),
        timeout=120,
        check=False,
    )
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.splitlines()[-1].startswith(
        f"acpo-record: error: timed out after 1 s waiting for topics in namespace {ns}"
    )
    assert not (tmp_path / "none").exists()
