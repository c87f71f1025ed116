"""The console scripts as separate processes: the three-node graph, and Ctrl-C on acpo-stack.

As root (CI) the three processes share one private network namespace (``unshare -n`` with
``lo`` up); otherwise they rely on ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a per-run
``ROS_DOMAIN_ID`` (set in tests/conftest.py) alone.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
TASK = "SafetyHalfCheetahVelocity-v1"


def private_network() -> list[str]:
    if os.geteuid() == 0 and shutil.which("unshare") and shutil.which("ip"):
        probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
        if probe.returncode == 0:
            return ["unshare", "-n"]
    return []


def ros_args(namespace: str, **params) -> str:
    items = " ".join(f"-p {k}:={v}" for k, v in params.items())
    return f"--ros-args -r __ns:={namespace} {items}"


def test_three_processes_train_one_epoch_and_shut_down_cleanly(tmp_path):
    run_dir = tmp_path / "run"
    shared = {"task": TASK, "num_envs": 4, "seed": 1, "steps_per_epoch": 800}
    sim = ros_args("/mp", **shared)
    executor = ros_args("/mp", steps_per_epoch=800)
    learner = ros_args(
        "/mp",
        **shared,
        total_steps=800,
        update_iters=2,
        run_dir=run_dir,
        tensorboard="false",
    )
    wrapper = private_network()
    script = f"""
        set -u
        {"ip link set lo up" if wrapper else ":"}
        {shlex.quote(str(BIN / "sim_node"))} {sim} > sim.log 2>&1 & S=$!
        {shlex.quote(str(BIN / "policy_executor"))} {executor} > executor.log 2>&1 & E=$!
        timeout 240 {shlex.quote(str(BIN / "learner_node"))} {learner} > learner.log 2>&1
        echo $? > learner.rc
        kill -INT $S $E
        wait $S; echo $? > sim.rc
        wait $E; echo $? > executor.rc
    """
    result = subprocess.run(
        [*wrapper, "bash", "-c", script], cwd=tmp_path, timeout=300, capture_output=True
    )
    logs = {p.name: p.read_text()[-2000:] for p in tmp_path.glob("*.log")}
    assert result.returncode == 0, (result.stderr, logs)
    codes = {name: (tmp_path / f"{name}.rc").read_text().strip() for name in ("learner", "sim")}
    codes["executor"] = (tmp_path / "executor.rc").read_text().strip()
    assert codes == {"learner": "0", "sim": "0", "executor": "0"}, logs
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in metrics] == [1]
    assert metrics[0]["ros/chunks_accepted"] == 1
    assert metrics[0]["policy/behaviour_logp_gap"] < 1e-5  # acted with the learner's policy
    assert json.loads((run_dir / "checkpoints" / "latest.json").read_text())["epoch"] == 1
    assert "Traceback" not in "".join(logs.values())


def test_ctrl_c_on_acpo_stack_leaves_a_final_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    args = [
        str(BIN / "acpo-stack"),
        f"--task={TASK}",
        "--num-envs=4",
        "--steps-per-epoch=400",
        "--total-steps=400000",
        "--update-iters=2",
        "--checkpoint-every=100000",  # only the final checkpoint is written
        "--tensorboard=false",
        f"--run-dir={run_dir}",
    ]
    wrapper = private_network()
    command = " ".join(shlex.quote(a) for a in args)
    script = f"{'ip link set lo up; ' if wrapper else ''}exec {command}"
    proc = subprocess.Popen(
        [*wrapper, "bash", "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    metrics = run_dir / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
            break
        time.sleep(0.1)
    else:
        proc.kill()
        pytest.fail(f"no progress: {proc.communicate()[0][-2000:]!r}")
    proc.send_signal(signal.SIGINT)
    output = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode == 130, output[-2000:]
    assert "Traceback" not in output
    epochs = len(metrics.read_text().splitlines())
    latest = json.loads((run_dir / "checkpoints" / "latest.json").read_text())
    assert latest["epoch"] == epochs >= 2  # the last completed epoch, nothing half-done
