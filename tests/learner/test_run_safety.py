"""Nothing lost, nothing corrupted: checkpoint checksums, resume from the newest intact
checkpoint, stale temporaries, fresh runs in used directories, the run directory lock, resume
with changed settings, torn metrics lines, and signals during a checkpoint write."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from acpo_learner.algos.acpo import ACPOConfig
from acpo_learner.algos.ppo import PPOConfig
from acpo_learner.core import checkpoint
from acpo_learner.core.checkpoint import CheckpointError
from acpo_learner.runner import (
    ResumeMismatch,
    RunConfig,
    RunDirBusy,
    RunDirError,
    RunDirLock,
    RunDirNotEmpty,
    TaskSpec,
    TrainingSession,
    interrupt,
    latest_checkpoint,
    load_algorithm,
    read_metrics,
    resume_differences,
    rollout_epoch,
    signals_deferred,
    strip_timing,
    train,
)

EPOCHS = 4
TOY_SPEC = TaskSpec(2, 2, ("cost",))


def configs(run_dir, seed=0, algo_kw=None, **run_kw):
    values = {"task": "SafetyToyBudget-v0", "num_envs": 2, "progress": False}
    run = RunConfig(**{**values, "tensorboard": False, **run_kw}, seed=seed, run_dir=str(run_dir))
    values = {
        "total_steps": 200 * EPOCHS,
        "steps_per_epoch": 200,
        "batch_size": 50,
        "update_iters": 2,
        "cost_limit": (10.0,),
        **(algo_kw or {}),
    }
    return run, ACPOConfig(**values)


class Stop(Exception):
    pass


def train_until(run, algo, epoch):
    def stop(record):
        if record["epoch"] == epoch:
            raise Stop

    with pytest.raises(Stop):
        train(run, algo, on_epoch=stop)


def flip_last_byte(path):
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # inside the tensor data: the header still parses
    path.write_bytes(bytes(data))


# --------------------------------------------------------------------------- checksums


def saved(tmp_path):
    path = checkpoint.save(tmp_path / "ckpt", {"w": torch.arange(6.0)}, {"epoch": 3})
    return path, path / checkpoint.TENSORS_FILE, path / checkpoint.STATE_FILE


def test_state_json_records_the_checksums(tmp_path):
    path, tensors, state = saved(tmp_path)
    document = json.loads(state.read_text())
    recorded = document[checkpoint.CHECKSUMS]
    import hashlib

    assert recorded[checkpoint.TENSORS_FILE] == {
        "sha256": hashlib.sha256(tensors.read_bytes()).hexdigest(),
        "bytes": tensors.stat().st_size,
    }
    assert len(recorded[checkpoint.STATE_FILE]["sha256"]) == 64
    loaded, meta = checkpoint.load(path)
    assert loaded["w"].tolist() == list(range(6)) and meta == {"epoch": 3}


def test_a_bit_flip_in_the_tensors_is_detected(tmp_path):
    path, tensors, _ = saved(tmp_path)
    flip_last_byte(tensors)
    with pytest.raises(CheckpointError, match=r"tensors\.safetensors does not match its recorded"):
        checkpoint.load(path)


def test_an_edited_state_json_is_detected(tmp_path):
    path, _, state = saved(tmp_path)
    state.write_text(state.read_text().replace('"epoch": 3', '"epoch": 4'))
    with pytest.raises(CheckpointError, match=r"state\.json does not match its recorded sha256"):
        checkpoint.load(path)


def test_truncated_and_missing_files_are_checkpoint_errors(tmp_path):
    path, tensors, state = saved(tmp_path)
    data = tensors.read_bytes()
    tensors.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"has \d+ bytes, \d+ were written"):
        checkpoint.load(path)
    tensors.unlink()
    with pytest.raises(CheckpointError, match=r"tensors\.safetensors is missing"):
        checkpoint.load(path)
    text = state.read_text()
    state.write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match=r"state\.json is unreadable"):
        checkpoint.load(path)
    state.unlink()
    with pytest.raises(CheckpointError, match=r"state\.json is missing"):
        checkpoint.load(path)
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        checkpoint.load(tmp_path / "nowhere")


def test_a_checkpoint_without_checksums_loads_with_a_warning(tmp_path, caplog):
    path, tensors, state = saved(tmp_path)
    document = json.loads(state.read_text())
    del document[checkpoint.CHECKSUMS]  # as written before checksums were recorded
    state.write_text(json.dumps(document))
    with caplog.at_level(logging.WARNING):
        loaded, _ = checkpoint.load(path)
    assert loaded["w"].tolist() == list(range(6))
    assert "without checksums" in caplog.text
    data = tensors.read_bytes()
    tensors.write_bytes(data[:-7])  # unverifiable, but safetensors sees the truncation
    with pytest.raises(CheckpointError, match=r"tensors\.safetensors is unreadable"):
        checkpoint.load(path)


# --------------------------------------------------------------------------- fallback


def test_resume_falls_back_to_the_previous_checkpoint_exactly(tmp_path, caplog):
    full = [strip_timing(r) for r in train(*configs(tmp_path / "full"))]
    run, algo = configs(tmp_path / "split", keep_checkpoints=10)
    train_until(run, algo, 3)
    ckpts = tmp_path / "split" / "checkpoints"
    flip_last_byte(ckpts / "epoch_000003" / checkpoint.TENSORS_FILE)

    with caplog.at_level(logging.WARNING):  # acpo-eval's path: the newest intact one
        evaluated, meta = load_algorithm(tmp_path / "split")
    assert evaluated.epoch == 2 and meta["epoch"] == 2
    assert "skipping checkpoint epoch_000003" in caplog.text
    caplog.clear()

    resumed, _ = configs(tmp_path / "split", keep_checkpoints=10, resume=True)
    with caplog.at_level(logging.WARNING):
        records = train(resumed, algo)
    assert [r["epoch"] for r in records] == [3, 4]  # epoch 3 trained again
    assert "skipping checkpoint epoch_000003" in caplog.text
    assert "does not match its recorded sha256" in caplog.text
    split = [strip_timing(r) for r in read_metrics(tmp_path / "split")]
    assert [r["epoch"] for r in split] == [1, 2, 3, 4]
    assert split == full
    # the corrupt one was moved aside (not pruned against), epoch 3 written anew
    assert (ckpts / "epoch_000003.corrupt").is_dir()
    assert latest_checkpoint(tmp_path / "split").name == "epoch_000004"
    a, _ = load_algorithm(tmp_path / "full")
    b, _ = load_algorithm(tmp_path / "split")
    for pa, pb in zip(a.core.actor.parameters(), b.core.actor.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_no_intact_checkpoint_fails_and_writes_nothing(tmp_path):
    run, algo = configs(tmp_path / "run")
    train_until(run, algo, 2)
    for ckpt in (tmp_path / "run" / "checkpoints").glob("epoch_*"):
        flip_last_byte(ckpt / checkpoint.TENSORS_FILE)
    before = (tmp_path / "run" / "metrics.jsonl").read_text()
    resumed, _ = configs(tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="none of its 2 checkpoints is intact"):
        train(resumed, algo)
    with pytest.raises(CheckpointError, match="none of its 2 checkpoints is intact"):
        load_algorithm(tmp_path / "run")
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == before


def test_resume_without_a_checkpoint_is_an_error(tmp_path):
    run, algo = configs(tmp_path / "missing", resume=True)
    with pytest.raises(CheckpointError, match="missing does not exist"):
        train(run, algo)
    assert not (tmp_path / "missing").exists()
    (tmp_path / "empty").mkdir()
    run, algo = configs(tmp_path / "empty", resume=True)
    with pytest.raises(CheckpointError, match="empty has no checkpoint"):
        train(run, algo)


# --------------------------------------------------------------------------- temporaries


def test_stale_temporaries_are_removed_on_the_next_start(tmp_path):
    run_dir = tmp_path / "run"
    run, algo = configs(run_dir, keep_checkpoints=10)
    train_until(run, algo, 2)
    ckpts = run_dir / "checkpoints"
    ours = [
        ckpts / ".epoch_000003.tmp-ab12cd_3",  # a killed checkpoint save
        ckpts / ".epoch_000003.k2j3h4a1",  # the same, named as earlier versions did
        ckpts / ".latest.json.tmp-x9y8z7w6",
        run_dir / ".run.json.tmp-qwertyu1",
        run_dir / ".metrics.jsonl.tmp-asdfghj2",
        run_dir / "metrics.tmp",
    ]
    ours[0].mkdir()
    (ours[0] / checkpoint.TENSORS_FILE).write_bytes(b"partial")
    ours[1].mkdir()
    for path in ours[2:]:
        path.write_text("partial")
    # a cut-short replacement: epoch 2 renamed to .old, the new one not yet in place
    os.replace(ckpts / "epoch_000002", ckpts / ".epoch_000002.old")
    (ckpts / ".epoch_000001.old").mkdir()  # its checkpoint exists: a leftover
    others = [
        ckpts / "notes.txt",
        ckpts / ".epoch_000003.tmp-short",
        run_dir / ".bashrc.old",
        run_dir / ".run.json.backup",
        run_dir / "train.log",
    ]
    for path in others:
        path.write_text("keep me")

    resumed, _ = configs(run_dir, keep_checkpoints=10, resume=True)
    records = train(resumed, algo)
    assert [r["epoch"] for r in records] == [3, 4]  # resumed from the restored epoch 2
    for path in ours:
        assert not path.exists(), path
    assert not (ckpts / ".epoch_000002.old").exists()
    assert not (ckpts / ".epoch_000001.old").exists()
    for path in others:
        assert path.read_text() == "keep me", path


def test_a_killed_save_leaves_only_a_temporary_that_the_next_start_removes(tmp_path):
    (tmp_path / "ckpt").mkdir()
    leftover = tmp_path / ".ckpt.tmp-abcdefgh"
    leftover.mkdir()
    removed = checkpoint.remove_stale_temporaries(tmp_path, r"ckpt")
    assert removed == [leftover] and not leftover.exists() and (tmp_path / "ckpt").is_dir()


# --------------------------------------------------------------------------- fresh runs


def test_a_fresh_run_refuses_a_directory_that_holds_a_run(tmp_path):
    run_dir = tmp_path / "run"
    run, algo = configs(run_dir)
    train_until(run, algo, 1)
    (run_dir / "train.log").write_text("not ours")
    before = (run_dir / "metrics.jsonl").read_text()
    with pytest.raises(RunDirNotEmpty, match=r"already holds a run.*--resume true.*--overwrite"):
        train(run, algo)
    assert (run_dir / "metrics.jsonl").read_text() == before  # nothing lost
    assert latest_checkpoint(run_dir).name == "epoch_000001"

    # checkpoints alone count too (metrics deleted by hand)
    (run_dir / "metrics.jsonl").unlink()
    with pytest.raises(RunDirNotEmpty, match=r"\(checkpoints/\)"):
        train(run, algo)

    overwrite, _ = configs(run_dir, overwrite=True, tensorboard=True)
    (run_dir / "metrics.jsonl").write_text('{"epoch": 7}\n')
    (run_dir / "tb").mkdir()
    (run_dir / "tb" / "old.events").write_text("old")
    records = train(overwrite, ACPOConfig(**{**vars(algo), "total_steps": 200}))
    assert [r["epoch"] for r in read_metrics(run_dir)] == [1] == [r["epoch"] for r in records]
    assert not (run_dir / "tb" / "old.events").exists()
    assert (run_dir / "train.log").read_text() == "not ours"  # only the run's own files go
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [
        "epoch_000001",
        "latest.json",
    ]


def test_what_a_run_stopped_before_its_first_epoch_left_is_no_run(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text("{}")
    (run_dir / "metrics.jsonl").write_text("")
    (run_dir / "train.log").write_text("log")
    run, algo = configs(run_dir)
    records = train(run, ACPOConfig(**{**vars(algo), "total_steps": 200}))
    assert len(records) == 1 and (run_dir / "train.log").read_text() == "log"


def test_resume_and_overwrite_exclude_each_other():
    with pytest.raises(ValueError, match="resume and overwrite exclude each other"):
        RunConfig(resume=True, overwrite=True)


# --------------------------------------------------------------------------- the lock


def test_a_second_trainer_on_one_directory_is_refused(tmp_path):
    run, algo = configs(tmp_path / "run")
    first = TrainingSession(run, algo, TOY_SPEC)
    try:
        busy = rf"run is in use by another trainer \(pid {os.getpid()} on "
        with pytest.raises(RunDirBusy, match=busy):
            TrainingSession(run, algo, TOY_SPEC)
        # refused before touching anything: the first session's files are intact
        assert (tmp_path / "run" / "run.json").is_file()
    finally:
        first.close()
    second = TrainingSession(run, algo, TOY_SPEC)  # released by close()
    second.close()


def test_a_second_trainer_process_is_refused_and_a_dead_holder_releases(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from acpo_learner.runner import "
            "RunDirLock; RunDirLock(Path(sys.argv[1])); print('locked', flush=True); "
            "time.sleep(600)",
            str(run_dir),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunDirBusy, match=rf"\(pid {holder.pid} on "):
            RunDirLock(run_dir)
    finally:
        holder.kill()  # SIGKILL: no clean-up code runs, the kernel drops the lock
        holder.wait()
    RunDirLock(run_dir).release()


def test_a_failed_start_releases_the_lock(tmp_path):
    (tmp_path / "run").mkdir()
    run, algo = configs(tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="has no checkpoint"):  # after taking the lock
        TrainingSession(run, algo, TOY_SPEC)
    RunDirLock(tmp_path / "run").release()


# --------------------------------------------------------------------------- resume settings


@pytest.mark.parametrize(
    "run_kw, algo_kw, message",
    [
        ({"seed": 1}, {}, "seed from 0 to 1"),
        ({"num_envs": 4}, {}, "num_envs from 2 to 4"),
        ({"clip_actions": False}, {}, "clip_actions from True to False"),
        ({}, {"actor_lr": 1e-3}, "actor_lr from 0.0003 to 0.001"),
        ({}, {"rho": 0.5, "gamma": 0.9}, "gamma from 0.99 to 0.9, rho from 0.1 to 0.5"),
        ({}, {"cost_limit": (5.0,)}, "cost_limit from (10.0,) to (5.0,)"),
    ],
)
def test_resume_refuses_changed_settings(tmp_path, run_kw, algo_kw, message):
    run_dir = tmp_path / "run"
    train_until(*configs(run_dir), 1)
    before = sorted(p.name for p in run_dir.rglob("*"))
    run, algo = configs(run_dir, resume=True, algo_kw=algo_kw, **run_kw)
    with pytest.raises(ResumeMismatch) as error:
        train(run, algo)
    assert f"other settings: {message} (see epoch_000001)" in str(error.value)
    assert sorted(p.name for p in run_dir.rglob("*")) == before


def test_resume_refuses_another_algorithm_or_task(tmp_path):
    run_dir = tmp_path / "run"
    train_until(*configs(run_dir), 1)
    run, _ = configs(run_dir, resume=True)
    ppo = RunConfig(**{**vars(run), "algorithm": "ppo"})
    with pytest.raises(ResumeMismatch, match="algorithm from 'acpo' to 'ppo'"):
        train(ppo, PPOConfig(total_steps=800, steps_per_epoch=200, batch_size=50))
    _, meta = checkpoint.load(latest_checkpoint(run_dir))
    other = RunConfig(**{**vars(run), "task": "SafetyPointGoal1-v0"})
    assert resume_differences(other, configs(run_dir)[1], meta) == [
        ("task", "SafetyToyBudget-v0", "SafetyPointGoal1-v0")
    ]


def test_resume_may_change_where_and_how_often_it_writes_and_the_budget(tmp_path, caplog):
    run_dir = tmp_path / "run"
    run, algo = configs(run_dir)
    train_until(run, algo, 1)
    resumed, longer = configs(
        run_dir,
        resume=True,
        checkpoint_every=2,
        keep_checkpoints=5,
        tensorboard=True,
        progress=False,
        algo_kw={"total_steps": 200 * 3, "torch_threads": 2, "grad_backend": "hand"},
    )
    with caplog.at_level(logging.WARNING):
        records = train(resumed, longer)
    assert [r["epoch"] for r in records] == [2, 3]
    assert "total_steps changed from 800 to 600" in caplog.text
    assert "from epoch 1 on" in caplog.text


# --------------------------------------------------------------------------- metrics


def test_a_torn_last_metrics_line_is_dropped_and_a_corrupt_one_is_an_error(tmp_path, caplog):
    full = [strip_timing(r) for r in train(*configs(tmp_path / "full"))]
    run_dir = tmp_path / "run"
    run, algo = configs(run_dir)
    train_until(run, algo, 2)
    with open(run_dir / "metrics.jsonl", "a") as f:
        f.write('{"epoch": 3, "episode/ret')  # killed in the middle of epoch 3's line
    with caplog.at_level(logging.WARNING):
        assert [r["epoch"] for r in read_metrics(run_dir)] == [1, 2]
    assert "torn last line 3" in caplog.text
    train(configs(run_dir, resume=True)[0], algo)
    assert [strip_timing(r) for r in read_metrics(run_dir)] == full

    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    lines[1] = lines[1][:20]
    (run_dir / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(RunDirError, match="line 2 is not a metrics record"):
        read_metrics(run_dir)


# --------------------------------------------------------------------------- signals


@pytest.fixture
def ctrl_c_raises():
    """SIGINT raises KeyboardInterrupt during the test, whatever this process inherited (a
    background job of a non-interactive shell, such as a CI script started with ``&``, starts
    with SIGINT ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_signals_wait_until_the_block_is_done(ctrl_c_raises):
    reached = False
    with pytest.raises(KeyboardInterrupt):
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(100):  # the Python-level handler runs between bytecodes
                time.sleep(0.001)
            reached = True
    assert reached


def test_ctrl_c_during_a_checkpoint_write_lets_it_finish(tmp_path, monkeypatch, ctrl_c_raises):
    run, algo = configs(tmp_path / "run")
    session = TrainingSession(run, algo, TOY_SPEC)
    real = checkpoint.save_file

    def interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of the write
        time.sleep(0.01)
        return real(*args, **kwargs)

    monkeypatch.setattr(checkpoint, "save_file", interrupted)
    try:
        with pytest.raises(KeyboardInterrupt):
            session.save()
    finally:
        monkeypatch.undo()
        session.close()
    state, _ = checkpoint.load(tmp_path / "run" / "checkpoints" / "epoch_000000")
    assert state["core"]["epoch"] == 0


class _Finalized:
    """Receives the signal while its finalizer runs (as a torch or generator finalizer may)."""

    def __del__(self) -> None:
        interrupt(signal.SIGTERM, None)  # what the handler does when the signal lands here


def test_an_interrupt_that_python_drops_in_a_finalizer_still_stops_training(tmp_path, monkeypatch):
    """Python prints "Exception ignored in ..." and drops what a signal handler raises while
    a finalizer runs; the run must stop anyway, at the end of that update, and leave the
    last recorded epoch's checkpoint, as an interrupt in an update does."""
    from acpo_learner.runner import TrainingSession as Session

    run, algo = configs(tmp_path / "run")
    real = Session.update
    calls = []

    def update(self):
        calls.append(1)
        record = real(self)
        if len(calls) == 2:
            _Finalized()  # dropped at once: its __del__ gets the "signal"
        return record

    monkeypatch.setattr(Session, "update", update)
    with pytest.raises(KeyboardInterrupt):
        train(run, algo)
    assert len(calls) == 2
    assert [r["epoch"] for r in read_metrics(run.run_dir)] == [1]
    assert json.loads((tmp_path / "run" / "checkpoints" / "latest.json").read_text())["epoch"] == 1
    monkeypatch.undo()
    assert [r["epoch"] for r in train(configs(tmp_path / "again")[0], algo)] == [1, 2, 3, 4]


class Interrupted(Exception):
    pass


@pytest.mark.parametrize("where", ["rollout", "update", "before the record"])
def test_a_stop_anywhere_in_an_epoch_checkpoints_the_last_recorded_one(tmp_path, where):
    """With checkpoint_every > 1, close() writes the last epoch whose record is in
    metrics.jsonl, as it was at its end: not the state of a stop in the middle of the next
    epoch's rollout (its env steps and episodes), of its update (its half-trained networks),
    or between the update and its record (no checkpoint at all). A resume from it gives the
    metrics of a run that never stopped."""
    from safe_sim_bridge.vector import VectorEnv

    whole, _ = configs(tmp_path / "whole")
    _, algo = configs(None)
    uninterrupted = [strip_timing(r) for r in train(whole, algo)]
    run, _ = configs(tmp_path / "run", checkpoint_every=100)
    env = VectorEnv(run.task, run.num_envs, seed=run.seed, clip_actions=run.clip_actions)
    session = TrainingSession(run, algo, TOY_SPEC)
    try:
        for _ in range(2):
            rollout_epoch(session.algo, env)
            session.end_epoch(session.update())
        with pytest.raises(Interrupted):
            if where == "rollout":

                def stop(steps):
                    if steps >= 100:
                        raise Interrupted

                rollout_epoch(session.algo, env, stop)
            rollout_epoch(session.algo, env)
            if where == "update":
                core = session.algo.core

                def stop_before_the_epoch_ends(context):
                    del context
                    raise Interrupted  # the networks are trained, the epoch is not done

                core.finish_epoch = stop_before_the_epoch_ends
            session.update()
            raise Interrupted  # a signal before end_epoch() wrote the record
    finally:
        session.close()
        env.close()
    assert [r["epoch"] for r in read_metrics(run.run_dir)] == [1, 2]
    assert json.loads((tmp_path / "run" / "checkpoints" / "latest.json").read_text())["epoch"] == 2
    state, _ = checkpoint.load(tmp_path / "run" / "checkpoints" / "epoch_000002")
    reference, _ = checkpoint.load(tmp_path / "whole" / "checkpoints" / "epoch_000002")
    assert state["core"]["env_steps"] == reference["core"]["env_steps"] == 400
    assert_same_state(state, reference)
    resumed = train(RunConfig(**{**run.__dict__, "resume": True}), algo)
    recorded = [strip_timing(r) for r in read_metrics(run.run_dir)]
    assert [r["epoch"] for r in resumed] == [3, 4]
    assert recorded == uninterrupted


def assert_same_state(a, b, where="state"):
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same_state(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_state(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def test_a_save_from_another_thread_waits_for_the_epoch_being_written(tmp_path, monkeypatch):
    """The learner node's lifecycle callbacks save (deactivate) while its update thread may be
    writing an epoch's checkpoint: the second save waits for the first, then finds nothing
    left to write, instead of writing the same checkpoint at the same time."""
    import threading

    from acpo_learner import runner
    from safe_sim_bridge.vector import VectorEnv

    run, algo = configs(tmp_path / "run", checkpoint_every=2)
    env = VectorEnv(run.task, run.num_envs, seed=run.seed, clip_actions=run.clip_actions)
    session = TrainingSession(run, algo, TOY_SPEC)
    real, writing, writers, most = runner.save_checkpoint, threading.Event(), [0], [0]

    def slow_save(run_dir, epoch, *args):
        writers[0] += 1
        most[0] = max(most[0], writers[0])
        try:
            if epoch == 2 and not writing.is_set():
                writing.set()
                time.sleep(0.3)  # a slow disk: the other thread comes in meanwhile
            return real(run_dir, epoch, *args)
        finally:
            writers[0] -= 1

    monkeypatch.setattr(runner, "save_checkpoint", slow_save)
    answers = []

    def deactivate():
        writing.wait(60)
        answers.append(session.save_recorded())

    other = threading.Thread(target=deactivate)
    other.start()
    try:
        for _ in range(2):
            rollout_epoch(session.algo, env)
            session.end_epoch(session.update())  # epoch 2: due, written slowly
    finally:
        other.join()
        session.close()
        env.close()
    assert writing.is_set() and most[0] == 1
    assert answers == [None]  # epoch 2 was on disk by the time it could look
    state, _ = checkpoint.load(tmp_path / "run" / "checkpoints" / "epoch_000002")
    assert state["core"]["epoch"] == 2
