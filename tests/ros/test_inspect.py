"""``acpo-inspect`` (acpo_learner/cli/inspect.py): its pure formatters, and every subcommand
against a live composed stack.

The stack trains in a background thread of this process (its own rclpy ``Context``, a
namespace of its own) for as long as the module's tests need, then is stopped as Ctrl-C would
stop it. The subcommands run as functions with their own context, and as the console script
in a subprocess (same ``ROS_DOMAIN_ID``, LOCALHOST discovery: tests/conftest.py). Waits have
generous deadlines; nothing is asserted about how long anything takes.
"""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, UInt8MultiArray

from acpo_learner.algos import ACPOConfig
from acpo_learner.cli import inspect as insp
from acpo_learner.runner import RunConfig, read_metrics
from acpo_msgs_py import codec
from acpo_msgs_py.codec import Header, NodeStatus
from acpo_msgs_py.qos import qos_for

TASK = "SafetyHalfCheetahVelocity-v1"
NAMESPACE = f"/inspect_{os.getpid()}"
SCRIPT = Path(sys.executable).parent / "acpo-inspect"


def command(*args: str) -> list[str]:
    """The console script (the module where it is not installed, e.g. under colcon)."""
    if SCRIPT.exists():
        return [str(SCRIPT), *args]
    return [sys.executable, "-m", "acpo_learner.cli.inspect", *args]


def run_inspect(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return subprocess.run(
        command(*args), capture_output=True, text=True, env=env, timeout=timeout, check=False
    )


# ------------------------------------------------------------------ pure formatting
class _Trap:
    """Unpickling this would set ``fired``."""

    fired = False

    def __reduce__(self):
        return (_fire, ())


def _fire() -> None:
    _Trap.fired = True


def test_header_fields_are_named_and_identities_hex():
    header = Header("observation", seq=42, policy=3, sim=1, step=17, node=255, crc=16)
    assert insp.format_header(header) == (
        "observation seq=42 policy=3 sim=1 step=17 node=0xff crc=0x10"
    )


def test_array_summary_counts_non_finite_values():
    text = insp.summarize_array("obs", np.array([[1.0, np.nan], [np.inf, 3.0]], np.float32))
    assert text.startswith("obs  (2, 2) float32  min 1 mean 2 max 3")
    assert "NON-FINITE 2 of 4 (1 nan, 1 inf)" in text
    assert insp.summarize_array("x", np.zeros((0, 3))).endswith("empty")


def test_array_messages_are_decoded_with_the_codec():
    obs = np.arange(6, dtype=np.float32).reshape(2, 3)
    lines = insp.format_array_message(codec.encode_observation(obs, 9, 2, step=4, node=1))
    assert lines[0].startswith("observation seq=9 policy=2 sim=0 step=4 node=0x1 crc=0x")
    assert lines[1] == "  layout [1 header, 2 env, 3 obs]"
    assert lines[2] == "  observation  (2, 3) float32  min 0 mean 2.5 max 5"
    assert len(lines) == 3  # valid: no INVALID line
    action = codec.encode_action(np.ones((2, 3)), np.zeros(2), 9, 2)
    text = "\n".join(insp.format_array_message(action))
    assert "action:3,logp:1" in text and "  action  (2, 3)" in text and "  logp  (2, 1)" in text

    bad = insp.format_array_message(codec.encode_observation(np.full((1, 2), np.nan), 1, 1))
    assert "NON-FINITE 2 of 2" in bad[2] and bad[3].startswith("  INVALID: observation:")
    plain = Float32MultiArray()
    plain.layout.dim = [MultiArrayDimension(label="x", size=3, stride=1)]
    plain.data = [1.0, 2.0, 4.0]
    lines = insp.format_message(plain)
    assert lines[0].startswith("(not an ACPO array message")
    assert "data  (3,) float32  min 1 mean 2.333 max 4" in lines[2]


def test_policies_are_summarised_without_unpickling():
    tensors = {"w": np.ones((2, 3), np.float32), "b": np.zeros(3, np.float32)}
    msg = codec.encode_policy(tensors, 4, {"task": TASK, "long": "x" * 300}, learner=0xAB)
    sha = codec.decode_policy_label(msg).sha256
    lines = insp.format_policy_message(msg)
    assert lines[0] == f"policy version=4 sha256={sha} learner=0xab"
    text = "\n".join(lines)
    assert f"task  {TASK}" in text and "x" * 97 + "..." in text and "x" * 98 not in text
    assert "    b  (3,) float32" in text and "    w  (2, 3) float32" in text

    payload = pickle.dumps(_Trap())
    evil = UInt8MultiArray()
    digest = hashlib.sha256(payload).hexdigest()
    label = f"acpo/2 kind=policy version=1 format=safetensors sha256={digest}"
    evil.layout.dim = [MultiArrayDimension(label=label, size=len(payload), stride=len(payload))]
    evil.data = payload
    lines = insp.format_policy_message(evil)
    assert lines[0].startswith("policy version=1") and lines[-1].startswith("  INVALID: policy:")
    assert not _Trap.fired


def test_diagnostics_are_a_table():
    status = NodeStatus("WARN", "/ns/sim_node", "waiting for a policy", "", {"epoch": "3"})
    lines = insp.format_message(codec.encode_status(status))
    assert lines[0].split() == ["LEVEL", "NAME", "MESSAGE"]
    assert lines[1].split(None, 2) == ["WARN", "/ns/sim_node", "waiting for a policy"]
    assert [line.split() for line in lines[2:]] == [["schema", "acpo/2"], ["epoch", "3"]]


def test_qos_descriptions():
    assert insp.describe_qos(qos_for("observation")) == "RELIABLE VOLATILE KEEP_LAST(10)"
    assert insp.describe_qos(qos_for("policy")) == (
        "RELIABLE TRANSIENT_LOCAL KEEP_LAST(1) liveliness AUTOMATIC lease 2 s"
    )


def test_topic_names_and_the_contract():
    assert insp.resolve_topic("observation", "/acpo") == "/acpo/sim/observation"
    assert insp.resolve_topic("learner/policy", "/x/y") == "/x/y/learner/policy"
    assert insp.resolve_topic("/diagnostics", "/x") == "/diagnostics"
    with pytest.raises(insp.BadTopic):
        insp.resolve_topic("sim/bad topic", "/acpo")
    assert insp.contract_key("/x/y/learner/policy") == "policy"
    assert insp.contract_key("/diagnostics") == "diagnostics"
    assert insp.contract_key("/x/sim_node/transition_event") is None
    topic = insp.TopicInfo(
        "/x/learner/policy",
        ("std_msgs/msg/UInt8MultiArray",),
        (insp.Endpoint("/x/acpo_learner", "RELIABLE"),),
        (insp.Endpoint("/x/sim_node", "RELIABLE"),),
    )
    assert insp.format_topics([topic]).splitlines() == [
        "/x/learner/policy  [std_msgs/msg/UInt8MultiArray]  1 publisher, 1 subscriber",
        "  contract     latched: " + insp.describe_qos(qos_for("policy")),
        "  publisher    /x/acpo_learner  RELIABLE",
        "  subscriber   /x/sim_node      RELIABLE",
    ]


def test_rate_statistics():
    rate = insp.rate_stats([0.0, 0.1, 0.2, 0.4])
    assert rate.hz == pytest.approx(7.5) and rate.window == 3
    assert (rate.min, rate.max) == pytest.approx((0.1, 0.2))
    assert insp.format_rate(rate).startswith("average rate: 7.500 Hz  min: 0.1000s max: 0.2000s")
    assert insp.rate_stats([1.0]) is None and insp.format_rate(None) == "no new messages"


def test_metrics_columns_follow_the_algorithm():
    acpo = {
        "episode/return": 12.34,
        "episode/cost": 1.5,
        "acpo/lambda": 0.25,
        "acpo/xi": float("nan"),
        "acpo/xi_star": 1.0,
        "acpo/xi_branch": 2.0,
        "time/fps": 812.4,
    }
    columns = insp.metrics_columns(acpo)
    assert [c.title for c in columns] == ["EpRet", "EpCost", "acpo/lambda", "acpo/xi", "fps"]
    assert insp.format_metrics_header(columns).split() == ["epoch", *(c.title for c in columns)]
    row = insp.format_metrics_row(7, acpo, columns).split()
    assert row == ["7", "12.3", "1.50", "0.25", "nan", "812"]
    lag = {"episode/return": 1.0, "episode/cost/1": 2.0, "episode/cost/0": 3.0}
    lag |= {"lagrange/lambda/0": 0.1, "lagrange/lambda/1": 0.2, "lagrange/surrogate": 5.0}
    titles = [c.title for c in insp.metrics_columns(lag)]
    assert titles[:3] == ["EpRet", "EpCost/0", "EpCost/1"]
    assert titles[3:] == ["lagrange/lambda/0", "lagrange/lambda/1", "fps"]
    assert insp.format_metrics_row(1, lag, insp.metrics_columns(lag)).split()[-1] == "-"


@pytest.mark.parametrize(
    "args, message",
    [
        (["hz", "sim/observation", "--window", "0"], "--window: must be at least 1"),
        (["list", "--namespace", "acpo"], "--namespace: must be absolute"),
        (["echo", "x", "--timeout", "-1"], "--timeout: must be a non-negative"),
        (["metrics", "--count", "many"], "--count: expected an integer"),
        (["top"], "invalid choice"),
    ],
)
def test_bad_arguments_give_one_line(args, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        insp.main(args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("acpo-inspect: error:") and message in err


# ------------------------------------------------------------------ against a live stack
class Live(NamedTuple):
    namespace: str
    run_dir: Path
    thread: threading.Thread
    outcome: dict[str, Any]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A composed stack training (for far longer than the tests take) in ``NAMESPACE``."""
    import rclpy
    from rclpy.context import Context

    from acpo_learner.nodes.stack import run_stack
    from acpo_msgs_py.run import StopOnSignal

    run_dir = tmp_path_factory.mktemp("inspect") / "run"
    run = RunConfig(
        task=TASK, num_envs=4, seed=5, run_dir=str(run_dir), progress=False, tensorboard=False
    )
    algo = ACPOConfig(steps_per_epoch=800, total_steps=800 * 1000, update_iters=3, batch_size=100)
    context = Context()
    rclpy.init(context=context)
    stop = StopOnSignal()  # not entered: the test sets `requested` itself
    outcome: dict[str, Any] = {}

    def train() -> None:
        try:
            outcome["records"] = run_stack(run, algo, NAMESPACE, context, stop=stop)
        except BaseException as err:  # reported by the fixture's teardown
            outcome["error"] = err

    thread = threading.Thread(target=train, name="live-stack", daemon=True)
    thread.start()
    try:
        yield Live(NAMESPACE, run_dir, thread, outcome)
    finally:
        stop.requested = True
        if stop.executor is not None:
            stop.executor.wake()
        thread.join(timeout=300)
        rclpy.try_shutdown(context=context)
    assert not thread.is_alive(), "the stack did not stop"
    assert "error" not in outcome, outcome.get("error")


def _alive(live: Live) -> None:
    assert live.thread.is_alive(), f"the stack stopped: {live.outcome}"


def test_list_shows_the_latched_policy_and_its_endpoints(live):
    ns = live.namespace
    deadline = time.monotonic() + 180
    while True:  # discovery is gradual: list again until every endpoint has shown
        _alive(live)
        printed: list[str] = []
        topics = {t.name: t for t in insp.inspect_list(ns, timeout=120, out=printed.append)}
        policy = topics.get(f"{ns}/learner/policy")
        subs = {e.node for e in policy.subscribers} if policy else set()
        if policy and {f"{ns}/sim_node", f"{ns}/policy_executor"} <= subs:
            break
        assert time.monotonic() < deadline, printed
    assert policy.types == ("std_msgs/msg/UInt8MultiArray",)
    assert [e.node for e in policy.publishers] == [f"{ns}/acpo_learner"]
    for endpoint in (*policy.publishers, *policy.subscribers):
        assert endpoint.qos.startswith("RELIABLE TRANSIENT_LOCAL"), endpoint
    text = printed[0]
    assert f"{ns}/learner/policy  [std_msgs/msg/UInt8MultiArray]" in text
    assert re.search(rf"publisher +{ns}/acpo_learner +RELIABLE TRANSIENT_LOCAL", text)
    assert re.search(rf"subscriber +{ns}/sim_node +RELIABLE TRANSIENT_LOCAL", text)
    assert "/diagnostics" in topics and f"{ns}/sim/observation" in topics
    assert all(t.startswith(ns + "/") or t == "/diagnostics" for t in topics)


def test_echo_observation_decodes_the_header(live):
    _alive(live)
    printed: list[str] = []
    shown = insp.inspect_echo(
        "sim/observation", live.namespace, count=2, timeout=180, out=printed.append
    )
    assert shown == 2 and len(printed) == 2
    seqs = []
    for block in printed:
        lines = block.splitlines()
        assert lines[0] == f"--- {live.namespace}/sim/observation #{len(seqs) + 1} " + (
            "[std_msgs/msg/Float32MultiArray]"
        )
        fields = dict(part.split("=") for part in lines[1].split()[1:])
        assert lines[1].startswith("observation ")
        assert {"seq", "policy", "sim", "step", "learner", "sha", "node", "crc"} <= set(fields)
        assert lines[2] == "  layout [1 header, 4 env, 17 obs]"
        assert lines[3].startswith("  observation  (4, 17) float32  min ")
        assert "INVALID" not in block and "NON-FINITE" not in block
        seqs.append(int(fields["seq"]))
    assert seqs[1] > seqs[0]


def test_echo_policy_as_a_late_joiner(live):
    """The console script, end to end: the latched policy reaches a reader that joins late."""
    _alive(live)
    args = ["--count", "1", "--namespace", live.namespace, "--timeout", "180"]
    done = run_inspect("echo", "learner/policy", *args)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == f"--- {live.namespace}/learner/policy #1 [std_msgs/msg/UInt8MultiArray]"
    pattern = r"policy version=\d+ sha256=[0-9a-f]{64} learner=0x[0-9a-f]+"
    assert re.fullmatch(pattern, lines[1]), lines[1]
    text = done.stdout
    assert re.search(rf"\n    run/task +{TASK}\n", text)
    assert re.search(r"\n    actor\.log_std  \(6,\) float32  min ", text)
    assert "    obs_mean  (17,) float32" in text and "INVALID" not in text


def test_hz_gives_a_positive_rate(live):
    _alive(live)
    printed: list[str] = []
    rate = insp.inspect_hz(
        "sim/observation", live.namespace, window=50, duration=5, timeout=180, out=printed.append
    )
    assert rate is not None and rate.hz > 0 and 1 <= rate.window <= 50
    reports = [line for line in printed if line.startswith("average rate: ")]
    assert reports and all(float(line.split()[2]) > 0 for line in reports)


def test_metrics_line_matches_what_the_learner_wrote(live):
    _alive(live)
    printed: list[str] = []
    got = insp.inspect_metrics(live.namespace, count=1, timeout=600, out=printed.append)
    assert len(got) == 1 and len(printed) == 2
    cells = dict(zip(printed[0].split(), printed[1].split(), strict=True))
    assert list(cells) == ["epoch", "EpRet", "EpCost", "acpo/lambda", "acpo/xi", "fps"]
    epoch = int(cells["epoch"])
    deadline = time.monotonic() + 120  # metrics.jsonl is written before the message is sent
    while not (records := [r for r in read_metrics(live.run_dir) if r["epoch"] == epoch]):
        assert time.monotonic() < deadline, f"epoch {epoch} not in metrics.jsonl"
        time.sleep(0.5)
    record = records[-1]
    assert cells["EpRet"] == f"{record['episode/return']:.1f}"
    assert cells["EpCost"] == f"{record['episode/cost']:.2f}"
    assert cells["acpo/lambda"] == insp.format_number(record["acpo/lambda"])
    assert cells["acpo/xi"] == insp.format_number(record["acpo/xi"])
    assert cells["fps"] == f"{record['time/fps']:.0f}"
    values = got[0].values  # every statistic, exactly as written
    assert got[0].epoch == epoch and set(values) == set(record) - {"epoch"}
    for key, value in values.items():
        assert value == record[key] or (math.isnan(value) and math.isnan(record[key])), key


# ------------------------------------------------------------------ failures, as a user sees them
def test_nothing_to_read_times_out_in_one_line():
    ns = f"/inspect_nothing_{os.getpid()}"
    done = run_inspect("echo", "sim/observation", "--namespace", ns, "--timeout", "1")
    assert done.returncode == 1 and done.stdout == ""
    last = done.stderr.splitlines()[-1]
    assert last == (
        f"acpo-inspect: error: timed out after 1 s waiting for a message on {ns}/sim/observation"
    )
    assert "Traceback" not in done.stderr
    done = run_inspect("list", "--namespace", ns, "--timeout", "1")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.splitlines()[-1].startswith(
        f"acpo-inspect: error: timed out after 1 s waiting for topics in namespace {ns}"
    )


def test_ctrl_c_exits_130_without_a_traceback():
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    ns = f"/inspect_nothing_{os.getpid()}"
    proc = subprocess.Popen(
        command("echo", "sim/observation", "--namespace", ns, "--timeout", "0"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        first = proc.stderr.readline()  # said once the wait has lasted a second
        assert first.startswith(f"acpo-inspect: waiting for a message on {ns}/sim/observation")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "Traceback" not in err and out == ""
