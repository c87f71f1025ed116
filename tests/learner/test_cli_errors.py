"""Bad input to every console script ends in one line on stderr (no traceback, no usage
block), exit status 2 for usage/configuration errors and 1 for a run directory that lets the
command down; SIGINT (even when started ignored) and SIGTERM end acpo-train with a checkpoint
of its last completed epoch."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from acpo_learner.cli import evaluate, export, plot, train
from acpo_learner.core import checkpoint
from acpo_learner.runner import LOCK_FILE, read_metrics

BIN = Path(sys.executable).parent
TOY = [
    "--task=SafetyToyBudget-v0",
    "--num-envs=2",
    "--steps-per-epoch=200",
    "--update-iters=1",
    "--batch-size=50",
    "--progress=false",
    "--tensorboard=false",
]


def one_line(capsys, prefix: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and "usage:" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prefix}: error: "), err
    return lines[0]


def trained(tmp_path, epochs=2, name="run") -> Path:
    run_dir = tmp_path / name
    assert train.main([*TOY, f"--steps={200 * epochs}", f"--run-dir={run_dir}"]) == 0
    return run_dir


def corrupt_all(run_dir: Path) -> None:
    for ckpt in (run_dir / "checkpoints").glob("epoch_*"):
        path = ckpt / checkpoint.TENSORS_FILE
        data = bytearray(path.read_bytes())
        data[-1] ^= 0xFF
        path.write_bytes(bytes(data))


# --------------------------------------------------------------------------- acpo-train


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--gamma", "abc"], "argument --gamma: invalid float value: 'abc'"),
        (["--num-envs", "0"], "num_envs=0 is below its minimum 1"),
        (["--task", "NoSuchTask-v0"], "task 'NoSuchTask-v0': "),
        (["--steps-per-epoch", "201"], "steps_per_epoch=201 is not a multiple of num_envs=2"),
        (["--resume", "true", "--overwrite", "true"], "resume and overwrite exclude each other"),
        (["--resume", "maybe"], "expected a boolean, got 'maybe'"),
        (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    ],
)
def test_train_usage_errors(tmp_path, capsys, argv, expected):
    assert status(train.main, [*TOY, f"--run-dir={tmp_path / 'run'}", *argv]) == 2
    assert expected in one_line(capsys, "acpo-train")
    assert not (tmp_path / "run").exists()


def status(main, argv: list[str]) -> int:
    """What a console script exits with: main's return value, or argparse's SystemExit."""
    try:
        return main(argv)
    except SystemExit as exit_info:
        return int(exit_info.code)


def test_unknown_algorithm_is_one_line(capsys):
    assert status(train.main, ["--algo", "nope"]) == 2
    assert "invalid choice: 'nope'" in one_line(capsys, "acpo-train")


def test_train_run_dir_errors(tmp_path, capsys):
    run_dir = trained(tmp_path)
    capsys.readouterr()
    argv = [*TOY, "--steps=400", f"--run-dir={run_dir}"]
    assert train.main(argv) == 2  # a fresh run where one is
    assert "already holds a run" in one_line(capsys, "acpo-train")
    assert train.main([*argv, "--resume=true", "--seed=5"]) == 2
    assert "seed from 0 to 5" in one_line(capsys, "acpo-train")
    (tmp_path / "empty").mkdir()
    assert train.main([*TOY, "--resume=true", f"--run-dir={tmp_path / 'empty'}"]) == 1
    assert "has no checkpoint" in one_line(capsys, "acpo-train")
    with open(run_dir / LOCK_FILE, "a") as held:  # another trainer holds the lock
        fcntl.flock(held, fcntl.LOCK_EX)
        assert train.main([*argv, "--resume=true"]) == 1
        assert f"{run_dir} is in use by another trainer" in one_line(capsys, "acpo-train")
    corrupt_all(run_dir)
    assert train.main([*argv, "--resume=true"]) == 1
    assert "none of its 2 checkpoints is intact" in one_line(capsys, "acpo-train")
    (tmp_path / "file").write_text("")
    assert train.main([*TOY, f"--run-dir={tmp_path / 'file' / 'run'}"]) == 1
    one_line(capsys, "acpo-train")


def test_overwrite_replaces_the_run(tmp_path, capsys):
    run_dir = trained(tmp_path, epochs=2)
    argv = [*TOY, "--steps=200", f"--run-dir={run_dir}", "--overwrite=true"]
    assert train.main(argv) == 0
    assert [r["epoch"] for r in read_metrics(run_dir)] == [1]


# --------------------------------------------------------------------------- acpo-eval


def test_eval_errors(tmp_path, capsys):
    assert status(evaluate.main, [str(tmp_path / "nowhere")]) == 2
    assert "no such checkpoint or run directory" in one_line(capsys, "acpo-eval")
    run_dir = trained(tmp_path)
    capsys.readouterr()
    assert status(evaluate.main, [str(run_dir), "--seeds", "0"]) == 2
    assert "--seeds must be at least 1, got 0" in one_line(capsys, "acpo-eval")
    assert status(evaluate.main, [str(run_dir), "--task", "SafetyPointGoal1-v0"]) == 2
    assert "observation/action sizes" in one_line(capsys, "acpo-eval")
    assert status(evaluate.main, [str(tmp_path)]) == 1  # a directory that holds no checkpoint
    one_line(capsys, "acpo-eval")
    not_a_policy = tmp_path / "policy.safetensors"
    not_a_policy.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
    assert status(evaluate.main, [str(not_a_policy)]) == 1
    assert "not a policy file" in one_line(capsys, "acpo-eval")
    record = run_dir.parent / "record"
    record.mkdir()
    assert export.main([str(run_dir), "--out", str(record / "policy.safetensors")]) == 0
    (record / "run.json").write_text("[1, 2]")
    assert status(evaluate.main, [str(record)]) == 1
    assert "not a run's run.json" in one_line(capsys, "acpo-eval")
    not_a_policy.write_text("not safetensors")
    assert status(evaluate.main, [str(not_a_policy)]) == 1
    assert "not a safetensors file" in one_line(capsys, "acpo-eval")
    not_a_policy.unlink()
    # the newest checkpoint corrupted: the previous one is evaluated
    newest = run_dir / "checkpoints" / "epoch_000002" / checkpoint.TENSORS_FILE
    newest.write_bytes(newest.read_bytes()[:-3])
    assert status(evaluate.main, [str(run_dir), "--seeds=1", "--episodes=1"]) == 0
    assert "epoch 1, deterministic policy" in capsys.readouterr().out
    corrupt_all(run_dir)
    assert status(evaluate.main, [str(run_dir)]) == 1
    assert "none of its 2 checkpoints is intact" in one_line(capsys, "acpo-eval")
    assert status(evaluate.main, [str(run_dir / "checkpoints" / "epoch_000001")]) == 1
    assert "does not match its recorded sha256" in one_line(capsys, "acpo-eval")


# --------------------------------------------------------------------------- acpo-plot


def test_plot_errors(tmp_path, capsys):
    def plot_status(argv):
        return status(plot.main, [*argv, "--out", str(tmp_path / "out.png")])

    assert plot_status([str(tmp_path / "nowhere")]) == 2
    assert "not a run directory" in one_line(capsys, "acpo-plot")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text('{"run": ')  # truncated
    assert plot_status([str(run_dir)]) == 1
    assert "is not a run description" in one_line(capsys, "acpo-plot")
    (run_dir / "run.json").write_text(
        json.dumps({"algorithm": "ppo", "run": {"task": "T"}, "algorithm_config": {}})
    )
    assert plot_status([str(run_dir)]) == 1
    assert "cost_limit" in one_line(capsys, "acpo-plot")
    meta = {"algorithm": "ppo", "run": {"task": "T"}, "algorithm_config": {"cost_limit": [1]}}
    (run_dir / "run.json").write_text(json.dumps(meta))
    (run_dir / "metrics.jsonl").write_text('{"epoch": 1, "x\n{"epoch": 2}\n')
    assert plot_status([str(run_dir)]) == 1
    assert "line 1 is not a metrics record" in one_line(capsys, "acpo-plot")


# --------------------------------------------------------------------------- acpo-stack


def test_stack_bad_values_are_one_line(capsys):
    from acpo_learner.nodes import stack

    assert stack.main(["--gamma", "nan"]) == 2
    assert "gamma=nan is not a finite number" in one_line(capsys, "acpo-stack")


# --------------------------------------------------------------------------- signals


def start_training(run_dir: Path, ignore_sigint: bool) -> subprocess.Popen:
    args = [
        str(BIN / "acpo-train"),
        *TOY,
        "--steps=100000000",
        "--checkpoint-every=100000",  # only the final checkpoint, written on the way out
        f"--run-dir={run_dir}",
    ]

    def ignore() -> None:  # what bash does to `cmd &` in a non-interactive shell
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    return subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        preexec_fn=ignore if ignore_sigint else None,
    )


@pytest.mark.parametrize(
    "sig, ignore_sigint",
    [(signal.SIGINT, True), (signal.SIGTERM, False)],
    ids=["sigint-started-ignored", "sigterm"],
)
def test_a_signal_ends_acpo_train_with_a_checkpoint(tmp_path, sig, ignore_sigint):
    run_dir = tmp_path / "run"
    proc = start_training(run_dir, ignore_sigint)
    metrics = run_dir / "metrics.jsonl"
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"no progress: {proc.communicate(timeout=5)[0][-2000:]!r}")
        proc.send_signal(sig)
        output = proc.communicate(timeout=120)[0].decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, output[-2000:]
    assert "Traceback" not in output
    epochs = [r["epoch"] for r in read_metrics(run_dir)]
    assert f"interrupted; the last completed epoch, {epochs[-1]}, is checkpointed" in output
    latest = json.loads((run_dir / "checkpoints" / "latest.json").read_text())
    assert latest["epoch"] == epochs[-1] == len(epochs) >= 2
    state, _ = checkpoint.load(run_dir / "checkpoints" / latest["path"])
    assert state["core"]["epoch"] == epochs[-1]
    assert not list((run_dir / "checkpoints").glob(".*"))  # no temporaries left
    # the lock went with the process: a resume can start at once
    assert os.path.exists(run_dir / LOCK_FILE)
    with open(run_dir / LOCK_FILE) as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_an_interruption_says_what_is_left_to_resume(tmp_path, capsys):
    from acpo_learner.cli import errors

    run_dir = tmp_path / "run"
    assert errors.interrupted("acpo-train", str(run_dir)) == errors.INTERRUPTED
    assert f"no epoch completed, so {run_dir} holds nothing to resume" in capsys.readouterr().err
    checkpoint.save(run_dir / "checkpoints" / "epoch_000003", {}, {"epoch": 3})
    assert errors.interrupted("acpo-train", str(run_dir)) == errors.INTERRUPTED
    err = capsys.readouterr().err
    assert "acpo-train: interrupted; the last completed epoch, 3, is checkpointed in" in err
    assert "--resume true" in err


class _Interrupted(torch.autograd.Function):
    """A backward that is interrupted, as a signal handler raising in it would be."""

    @staticmethod
    def forward(ctx, x):
        return x * 2

    @staticmethod
    def backward(ctx, grad):
        raise KeyboardInterrupt


def _interrupted_backward_under_anomaly_mode() -> None:
    x = torch.ones(3, requires_grad=True)
    with torch.autograd.detect_anomaly(check_nan=False), pytest.raises(KeyboardInterrupt):
        _Interrupted.apply(x).sum().backward()


def test_an_interrupt_in_a_traced_backward_prints_no_forward_traceback(recwarn):
    # torch.compile traces backward under anomaly mode; an interrupt there makes torch warn
    # with the forward pass's stack, 30 lines ahead of acpo-train's one-line message.
    _interrupted_backward_under_anomaly_mode()
    assert any("Error detected in" in str(w.message) for w in recwarn.list)
    recwarn.clear()
    with train.quiet_traced_backward():
        _interrupted_backward_under_anomaly_mode()
    assert not [w for w in recwarn.list if "Error detected in" in str(w.message)]
