"""The offline runner: a plain Python loop that drives a task and an algorithm (no ROS).

One epoch = reset every env (seeded by the epoch index) → ``steps_per_epoch`` env steps with
the stochastic policy → ``update()`` → metrics (JSON lines + TensorBoard) → checkpoint.

Run directory layout::

    run.json                      run and algorithm configuration, task facts
    metrics.jsonl                 one JSON object per epoch (all update() statistics)
    tb/                           TensorBoard event files
    checkpoints/epoch_000012/     tensors.safetensors + state.json (atomic directory rename)
    checkpoints/latest.json       which checkpoint is the newest (atomic file replace)
    .lock                         flock()ed by the one trainer using the directory (its pid)

``resume=True`` continues from the newest intact checkpoint exactly: the same metrics as an
uninterrupted run with the same seed (timing statistics aside). A checkpoint that fails to
load (corrupted, truncated, missing files) is skipped with a warning for the next older one.
The resumed run must have the checkpoint's task, algorithm, seed, env count, action clipping
and algorithm hyperparameters (:data:`RESUME_MAY_CHANGE` lists what may change). Without
``resume`` a directory holding a run (metrics or checkpoints) is refused unless
``overwrite=True``, which deletes that run's files first (and only those).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import fcntl
import json
import logging
import os
import re
import shutil
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from acpo_learner import config as config_lib
from acpo_learner.algos import Algorithm, OnPolicyConfig, get_algorithm
from acpo_learner.config import ConfigError, option, validate
from acpo_learner.core import checkpoint, heap
from acpo_learner.core.buffer import Transition
from acpo_learner.core.checkpoint import CheckpointError

TIMING_PREFIX = "time/"
LOCK_FILE = ".lock"
CHECKPOINT_NAME = re.compile(r"epoch_(\d{6,})")
#: What a run directory holds of its own (``overwrite`` deletes these and nothing else).
RUN_FILES = ("run.json", "metrics.jsonl", "tb", "checkpoints")
#: Fields that may differ between a run and its resumption (the rest must not): where and how
#: often to write, how much to show, and how the same math is computed (threads, gradient
#: backend: equal up to float rounding). ``total_steps`` may grow (or shrink) the budget, as
#: bench/learning.py does; the actor LR decay then follows the new budget from the resumed
#: epoch on.
RESUME_MAY_CHANGE = (
    "run_dir",
    "resume",
    "overwrite",
    "checkpoint_every",
    "keep_checkpoints",
    "progress",
    "tensorboard",
    "total_steps",
    "torch_threads",
    "grad_backend",
)

LOGGER = logging.getLogger(__name__)


class RunDirError(ValueError):
    """A run directory that cannot be used as asked."""


class RunDirBusy(RunDirError):
    """Another trainer holds the run directory's lock."""


class RunDirNotEmpty(RunDirError):
    """A fresh run in a directory that already holds one (neither resume nor overwrite)."""


class ResumeMismatch(RunDirError):
    """A resume with a configuration that differs from the checkpoint's."""


@dataclass(frozen=True)
class RunConfig:
    """What to train and where to write it (the algorithm's own flags are separate)."""

    task: str = option("SafetyHalfCheetahVelocity-v1", "registered task id")
    algorithm: str = option("acpo", "algorithm name (see the registry)")
    seed: int = option(0, "seed of networks, sampling, shuffling and env resets", low=0)
    num_envs: int = option(8, "number of vectorised environments N", low=1)
    run_dir: str = option("runs/default", "run directory (created if missing)")
    resume: bool = option(False, "continue from the run directory's newest intact checkpoint")
    overwrite: bool = option(
        False, "start afresh in a run directory that holds a run, deleting its files"
    )
    checkpoint_every: int = option(1, "write a checkpoint every this many epochs", low=1)
    keep_checkpoints: int = option(3, "how many recent checkpoints to keep", low=1)
    clip_actions: bool = option(True, "clip scaled actions to the env's bounds")
    progress: bool = option(True, "show a progress bar")
    tensorboard: bool = option(True, "write TensorBoard event files")

    def __post_init__(self) -> None:
        validate(self)
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite exclude each other")


class MetricsWriter:
    """Appends per-epoch statistics to ``metrics.jsonl`` and TensorBoard (only writer).

    ``purge_step`` (the env steps of the epoch resumed from, plus one) hides the TensorBoard
    points of epochs past it, as ``metrics.jsonl`` is trimmed to the resumed epoch.
    """

    def __init__(
        self, run_dir: Path, tensorboard: bool, resume_epoch: int, purge_step: int | None = None
    ) -> None:
        self.path = run_dir / "metrics.jsonl"
        if self.path.exists():
            # Keep exactly the epochs covered by the checkpoint we resume from.
            kept = [r for r in read_metrics(run_dir) if r["epoch"] <= resume_epoch]
            checkpoint.write_text_atomic(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        self.file = open(self.path, "a")
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=purge_step, flush_secs=30)

    def write(self, record: dict[str, Any]) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            step = int(record.get("train/env_steps", record["epoch"]))
            for key, value in record.items():
                if key != "epoch" and isinstance(value, int | float):
                    self.tb.add_scalar(key, value, step)

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """The records of ``metrics.jsonl``. A torn last line (a writer killed mid-line: no
    newline after it) is skipped with a warning; any other unparseable line raises
    :class:`RunDirError`."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or not isinstance(record.get("epoch"), int):
                raise ValueError("not an epoch record")
        except ValueError as err:
            if number == len(lines):  # no newline after it: the write was cut short
                LOGGER.warning("%s: ignoring the torn last line %d (%s)", path, number, err)
                continue
            raise RunDirError(f"{path}: line {number} is not a metrics record ({err})") from None
        records.append(record)
    return records


class TaskSpec(NamedTuple):
    """What a learner needs to know about a task without simulating it (the action bounds:
    for the policy files a robot acts with, see ``Policy.to_message_parts``)."""

    obs_dim: int
    act_dim: int
    cost_names: tuple[str, ...]
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()

    @property
    def num_costs(self) -> int:
        return len(self.cost_names)


def task_spec(task: str) -> TaskSpec:
    """Observation/action sizes, cost names and action bounds of a registered task (builds
    one env)."""
    import gymnasium

    import safe_sim_bridge  # noqa: F401  (registers the tasks)

    env = gymnasium.make(task, disable_env_checker=True)
    try:
        space = env.action_space
        return TaskSpec(
            int(np.prod(env.observation_space.shape)),
            int(np.prod(space.shape)),
            tuple(env.unwrapped.cost_names),
            tuple(float(v) for v in np.asarray(space.low, np.float64).ravel()),
            tuple(float(v) for v in np.asarray(space.high, np.float64).ravel()),
        )
    finally:
        env.close()


def build_algorithm(
    run: RunConfig, algo_config: OnPolicyConfig, obs_dim: int, act_dim: int, num_costs: int
) -> Algorithm:
    cls = get_algorithm(run.algorithm)
    return cls(algo_config, obs_dim, act_dim, run.num_envs, num_costs, run.seed)


def checkpoint_metadata(run: RunConfig, algo: Algorithm, spec: Any) -> dict[str, Any]:
    """Everything needed to rebuild the algorithm (and its policy) from a checkpoint alone."""
    return {
        "run": config_lib.to_dict(run),
        "algorithm": algo.name,
        "algorithm_config": config_lib.to_dict(algo.config),
        "obs_dim": spec.obs_dim,
        "act_dim": spec.act_dim,
        "cost_names": list(spec.cost_names),
        "epoch": algo.epoch,
    }


def save_checkpoint(run_dir: Path, epoch: int, state: dict, metadata: dict, keep: int) -> Path:
    """Write ``state`` (the algorithm's at the end of ``epoch``) as the newest checkpoint and
    keep the ``keep`` newest."""
    ckpt_root = run_dir / "checkpoints"
    name = f"epoch_{epoch:06d}"
    path = checkpoint.save(ckpt_root / name, state, metadata)
    checkpoint.write_json_atomic(ckpt_root / "latest.json", {"epoch": epoch, "path": name})
    for stale in checkpoint_dirs(run_dir)[keep:]:
        shutil.rmtree(stale, ignore_errors=True)
    return path


def checkpoint_dirs(run_dir: str | Path) -> list[Path]:
    """The run directory's checkpoint directories (``epoch_NNNNNN``), newest first."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if CHECKPOINT_NAME.fullmatch(p.name) and p.is_dir()]
    return sorted(found, key=checkpoint_epoch, reverse=True)


def checkpoint_epoch(path: Path) -> int:
    """The epoch of a checkpoint directory ``epoch_NNNNNN``."""
    return int(CHECKPOINT_NAME.fullmatch(path.name)[1])


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint ``latest.json`` names (the newest checkpoint directory if that file is
    unreadable or names a missing one), or None without checkpoints. Not verified: see
    :func:`load_newest_checkpoint`."""
    pointer = Path(run_dir) / "checkpoints" / "latest.json"
    try:
        named = pointer.parent / json.loads(pointer.read_text())["path"]
        if named.is_dir():
            return named
    except (OSError, ValueError, KeyError, TypeError):
        pass
    found = checkpoint_dirs(run_dir)
    return found[0] if found else None


def load_newest_checkpoint(run_dir: str | Path) -> tuple[Path, dict, dict]:
    """``(path, state, metadata)`` of the newest checkpoint of ``run_dir`` that loads intact.

    Newer ones that fail to load are skipped, each with a warning naming it and why; raises
    :class:`CheckpointError` if there is no checkpoint or none is intact."""
    run_dir = Path(run_dir)
    candidates = checkpoint_dirs(run_dir)
    if not candidates:
        raise CheckpointError(f"{run_dir} has no checkpoint")
    failures = []
    for path in candidates:
        try:
            state, metadata = checkpoint.load(path)
        except CheckpointError as err:
            failures.append(f"{path.name}: {err}")
            LOGGER.warning("skipping checkpoint %s: %s", path.name, err)
            continue
        if failures:
            LOGGER.warning("using %s, the newest intact checkpoint of %s", path.name, run_dir)
        return path, state, metadata
    raise CheckpointError(
        f"{run_dir}: none of its {len(candidates)} checkpoints is intact (newest: {failures[0]})"
    )


def is_run_dir(path: Path) -> bool:
    return (path / "checkpoints").is_dir() or (path / "run.json").is_file()


def load_algorithm(path: str | Path) -> tuple[Algorithm, dict[str, Any]]:
    """Rebuild an algorithm from a checkpoint directory, or from a run directory's newest
    intact checkpoint (skipping corrupted newer ones with a warning)."""
    path = Path(path)
    if is_run_dir(path):
        path, state, meta = load_newest_checkpoint(path)
    else:
        state, meta = checkpoint.load(path)
    try:
        cls = get_algorithm(meta["algorithm"])
        algo_config = config_lib.from_dict(cls.config_class, meta["algorithm_config"])
        run = config_lib.from_dict(RunConfig, meta["run"])
        algo = cls(
            algo_config,
            meta["obs_dim"],
            meta["act_dim"],
            run.num_envs,
            len(meta["cost_names"]),
            run.seed,
        )
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{path}: its metadata does not describe an algorithm ({err})"
        ) from err
    algo.load_state_dict(state)
    return algo, meta


def resume_differences(
    run: RunConfig, algo_config: OnPolicyConfig, metadata: dict[str, Any]
) -> list[tuple[str, Any, Any]]:
    """``(field, recorded, requested)`` for every field outside :data:`RESUME_MAY_CHANGE` in
    which ``run``/``algo_config`` differ from a checkpoint's recorded configuration."""
    try:
        recorded_run = config_lib.from_dict(RunConfig, metadata["run"])
        recorded_algorithm = metadata["algorithm"]
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"the checkpoint's recorded configuration is unusable ({err})"
        ) from err
    pairs = [(recorded_run, run)]
    if recorded_algorithm == run.algorithm:
        try:
            recorded = config_lib.from_dict(type(algo_config), metadata["algorithm_config"])
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(
                f"the checkpoint's algorithm configuration is unusable ({err})"
            ) from err
        pairs.append((recorded, algo_config))
    diffs = []
    for old, new in pairs:
        for f in dataclasses.fields(old):
            a, b = getattr(old, f.name), getattr(new, f.name)
            if f.name not in RESUME_MAY_CHANGE and a != b:
                diffs.append((f.name, a, b))
    return diffs


class RunDirLock:
    """An exclusive ``flock`` on ``<run_dir>/.lock`` (which records the holder's pid and
    host), held until :meth:`release` or the process's end: the kernel drops it when the
    process dies. A second holder, in this process or another, gets :class:`RunDirBusy`."""

    def __init__(self, run_dir: Path) -> None:
        self.path = run_dir / LOCK_FILE
        self.fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self.fd, 200, 0).decode(errors="replace").strip()
            self.release()
            who = f" ({holder})" if holder else ""
            raise RunDirBusy(f"{run_dir} is in use by another trainer{who}") from None
        except BaseException:
            self.release()
            raise
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the only descriptor releases the flock
            self.fd = None


def clean_run_dir(run_dir: Path) -> None:
    """Remove the temporaries a killed writer left (under the lock only)."""
    checkpoint.remove_stale_temporaries(run_dir / "checkpoints", r"epoch_\d{6,}|latest\.json")
    checkpoint.remove_stale_temporaries(run_dir, r"run\.json|metrics\.jsonl")
    (run_dir / "metrics.tmp").unlink(missing_ok=True)  # MetricsWriter's of earlier versions


def holds_a_run(run_dir: Path) -> str | None:
    """What in ``run_dir`` belongs to a run that a fresh start would lose (None: nothing; a
    ``run.json``, an empty ``metrics.jsonl`` or ``tb/`` of a run stopped before its first
    epoch count as nothing)."""
    metrics = run_dir / "metrics.jsonl"
    if metrics.is_file() and metrics.read_text().strip():
        return "metrics.jsonl"
    root = run_dir / "checkpoints"
    if root.is_dir() and any(root.iterdir()):
        return "checkpoints/"
    return None


def remove_run_files(run_dir: Path) -> None:
    for name in RUN_FILES:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


#: Set by :func:`interrupt`; cleared by :func:`train` as it starts and ends.
_INTERRUPTED = threading.Event()


def interrupt(signum: int, frame: Any) -> None:
    """A SIGINT/SIGTERM handler that stops :func:`train` (``acpo-train`` installs it): it
    raises ``KeyboardInterrupt`` at once, and it also leaves a flag that :func:`train` checks
    after every rollout and every update. Python drops an exception that a signal handler
    raises while a finalizer runs (a ``__del__``, a weakref callback, an abandoned
    generator's ``close``: "Exception ignored in ..."), and the run would then train on to
    its end; the flag stops it at the next check."""
    del signum, frame
    _INTERRUPTED.set()
    raise KeyboardInterrupt


def _stop_if_interrupted() -> None:
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt  # an interrupt whose exception was dropped (see interrupt)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back until the block is done (then deliver them), so Ctrl-C never
    cuts a checkpoint write short. Only in the main thread (the only one signals reach);
    a signal that is ignored, or handled outside Python, is left alone."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler is not None and handler != signal.SIG_IGN:
            previous[sig] = signal.signal(sig, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for signum in dict.fromkeys(pending):
            handler = previous[signum]
            if callable(handler):
                handler(signum, None)
            else:  # SIG_DFL: the default action, now that the write is complete
                signal.raise_signal(signum)


def rollout_epoch(algo: Any, env: Any, progress: Callable[[int], None] | None = None) -> int:
    """One epoch of acting and recording (the offline loop's rollout; benchmarks and tests
    use it too): from ``env.reset_epoch`` until the algorithm's epoch is full. ``progress``
    gets the env steps so far after every vector step. Returns the env steps taken."""
    obs = env.reset_epoch(algo.epoch)
    steps, n = 0, env.num_envs
    while not algo.epoch_ready:
        action, logp = algo.act(obs)
        out = env.step(action)
        algo.record(Transition.of_step(obs, action, logp, out))
        obs = out.obs
        steps += n
        if progress is not None:
            progress(steps)
    return steps


class TrainingSession:
    """A run directory and the algorithm trained in it: resume, per-epoch metrics and
    checkpoints. The offline loop (:func:`train`) and the ROS learner node both drive one, so
    they write the same files the same way.

    ``close()`` writes a final checkpoint if the last completed epoch is not on disk yet (e.g.
    after Ctrl-C with ``checkpoint_every > 1``). It writes that epoch's state as it was when its
    record went to ``metrics.jsonl``, kept in memory until then: whatever the algorithm was
    doing when the run stopped (a rollout, an update, the record half written), the final
    checkpoint is the state of the last recorded epoch, and a resume from it continues as if
    the run had never stopped.
    """

    def __init__(self, run: RunConfig, algo_config: OnPolicyConfig, spec: TaskSpec) -> None:
        self.run, self.spec = run, spec
        self.run_dir = Path(run.run_dir)
        heap.return_large_blocks()  # a training process: its freed batches go back
        try:
            self.algo = build_algorithm(
                run, algo_config, spec.obs_dim, spec.act_dim, spec.num_costs
            )
        except ValueError as err:  # a config that does not fit the task or the env count
            raise ConfigError(str(err)) from err
        if run.resume and not self.run_dir.is_dir():
            raise CheckpointError(f"resume: {self.run_dir} does not exist")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.lock = RunDirLock(self.run_dir)
        try:
            self._open(run, algo_config, spec)
        except BaseException:
            self.lock.release()
            raise
        self.saved_epoch = self.algo.epoch
        self.updating = False
        # The last recorded epoch's state and checkpoint metadata, while it is not on disk.
        self._unsaved: tuple[dict[str, Any], dict[str, Any]] | None = None
        # The learner node saves from its lifecycle callbacks while its update thread may be
        # ending an epoch: one writer at a time, and a record with its state.
        self._saving = threading.RLock()

    def _open(self, run: RunConfig, algo_config: OnPolicyConfig, spec: TaskSpec) -> None:
        clean_run_dir(self.run_dir)
        purge_step = None
        if run.resume:
            if not checkpoint_dirs(self.run_dir):
                raise CheckpointError(f"resume: {self.run_dir} has no checkpoint")
            path, state, meta = load_newest_checkpoint(self.run_dir)
            self._check_resume(path, run, algo_config, meta)
            self.algo.load_state_dict(state)
            recorded_steps = meta["algorithm_config"].get("total_steps")
            if recorded_steps is not None and recorded_steps != algo_config.total_steps:
                LOGGER.warning(
                    "resume: total_steps changed from %s to %s; the actor LR decay follows the "
                    "new budget from epoch %d on",
                    recorded_steps,
                    algo_config.total_steps,
                    self.algo.epoch,
                )
            self._discard_newer_than(path)
            purge_step = self.algo.core.env_steps + 1
        else:
            found = holds_a_run(self.run_dir)
            if found is not None and not run.overwrite:
                raise RunDirNotEmpty(
                    f"{self.run_dir} already holds a run ({found}): continue it with "
                    "resume (--resume true), or delete it with overwrite (--overwrite true)"
                )
            remove_run_files(self.run_dir)
        meta = checkpoint_metadata(run, self.algo, spec)
        checkpoint.write_json_atomic(self.run_dir / "run.json", {**meta, "task": run.task})
        self.writer = MetricsWriter(
            self.run_dir, run.tensorboard, resume_epoch=self.algo.epoch, purge_step=purge_step
        )

    def _check_resume(
        self, path: Path, run: RunConfig, algo_config: OnPolicyConfig, meta: dict
    ) -> None:
        diffs = resume_differences(run, algo_config, meta)
        if diffs:
            changes = ", ".join(f"{name} from {a!r} to {b!r}" for name, a, b in diffs)
            raise ResumeMismatch(
                f"resume: {self.run_dir} was trained with other settings: {changes} "
                f"(see {path.name}); resume with its settings, or start a new run"
            )

    def _discard_newer_than(self, path: Path) -> None:
        """Move the checkpoints newer than the one resumed from (skipped as corrupt) out of
        the way: the resumed run writes those epochs anew, and pruning must not count them."""
        for newer in checkpoint_dirs(self.run_dir):
            if checkpoint_epoch(newer) <= checkpoint_epoch(path):
                break
            aside = newer.with_name(f"{newer.name}.corrupt")
            shutil.rmtree(aside, ignore_errors=True)
            os.replace(newer, aside)
            LOGGER.warning("moved %s aside to %s", newer, aside.name)

    @property
    def total_epochs(self) -> int:
        return self.algo.core.total_epochs

    @property
    def done(self) -> bool:
        return self.algo.epoch >= self.total_epochs

    def update(self) -> dict[str, Any]:
        """Run the algorithm's update on the recorded epoch; return the epoch's record."""
        self.updating = True
        try:
            stats = self.algo.update()
        finally:
            self.updating = False
        return {"epoch": self.algo.epoch, **stats}

    def end_epoch(self, record: dict[str, Any]) -> None:
        """Write the (completed) record and, when due, a checkpoint; else keep this epoch's
        state in memory for :meth:`save_recorded`."""
        state, meta = self.algo.state_dict(), checkpoint_metadata(self.run, self.algo, self.spec)
        due = self.algo.epoch % self.run.checkpoint_every == 0 or self.done
        # A copy unless it is written at once: the algorithm's tensors change from here on.
        unsaved = (state if due else copy.deepcopy(state), meta)
        with self._saving, signals_deferred():  # the record and its state, together
            self.writer.write(record)
            self._unsaved = unsaved
            if due:
                self._save(*unsaved)

    def save(self) -> Path:
        """Checkpoint the algorithm's state now (call it at an epoch boundary)."""
        return self._save(
            self.algo.state_dict(), checkpoint_metadata(self.run, self.algo, self.spec)
        )

    def _save(self, state: dict[str, Any], meta: dict[str, Any]) -> Path:
        epoch = int(meta["epoch"])
        with self._saving, signals_deferred():
            path = save_checkpoint(self.run_dir, epoch, state, meta, self.run.keep_checkpoints)
            self.saved_epoch, self._unsaved = epoch, None
        return path

    def save_recorded(self) -> Path | None:
        """Checkpoint the last epoch whose record is in ``metrics.jsonl``, if it is not on
        disk yet: its state as it was at its end, not the algorithm's now (which may be in the
        middle of the next epoch's rollout or update). Returns the checkpoint, or None."""
        with self._saving:
            unsaved = self._unsaved
            if unsaved is None or int(unsaved[1]["epoch"]) <= self.saved_epoch:
                return None
            return self._save(*unsaved)

    def close(self) -> None:
        """Final checkpoint (if due), close the files, release the run directory's lock."""
        try:
            self.save_recorded()
        finally:
            try:
                self.writer.close()
            finally:
                self.lock.release()


def train(
    run: RunConfig,
    algo_config: OnPolicyConfig,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Train to ``algo_config.total_steps``; return this call's per-epoch metric records."""
    import gymnasium

    from safe_sim_bridge.vector import VectorEnv

    try:
        env = VectorEnv(run.task, run.num_envs, seed=run.seed, clip_actions=run.clip_actions)
    except gymnasium.error.Error as err:  # an unknown or malformed task id
        raise ConfigError(f"task {run.task!r}: {err}") from err
    try:
        spec = TaskSpec(env.obs_dim, env.act_dim, env.cost_names)
        session = TrainingSession(run, algo_config, spec)
    except BaseException:
        env.close()
        raise
    algo = session.algo
    steps_per_epoch = algo_config.steps_per_epoch
    bar = None
    if run.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=session.total_epochs * steps_per_epoch,
            initial=algo.epoch * steps_per_epoch,
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            desc=f"{run.algorithm} {run.task}",
        )

    def advance_bar(steps: int) -> None:  # every ~1000 env steps of the epoch
        if steps % 1000 < run.num_envs:
            bar.update(steps - bar.n + algo.epoch * steps_per_epoch)

    records: list[dict[str, Any]] = []
    _INTERRUPTED.clear()
    try:
        while not session.done:
            start = time.perf_counter()
            rollout_epoch(algo, env, None if bar is None else advance_bar)
            rollout_time = time.perf_counter() - start
            _stop_if_interrupted()
            record = session.update()
            _stop_if_interrupted()
            elapsed = time.perf_counter() - start
            record.update(epoch_timing(steps_per_epoch, rollout_time, elapsed))
            session.end_epoch(record)
            records.append(record)
            if on_epoch is not None:
                on_epoch(record)
            if bar is not None:
                bar.update(algo.epoch * steps_per_epoch - bar.n)
                bar.set_postfix(**progress_fields(record))
    finally:
        _INTERRUPTED.clear()
        try:
            if bar is not None:
                bar.close()
            session.close()
        finally:
            env.close()
    return records


def epoch_timing(steps: int, rollout_time: float, elapsed: float) -> dict[str, float]:
    return {
        "time/rollout": rollout_time,
        "time/epoch": elapsed,
        "time/fps": steps / elapsed,
        "time/rollout_fps": steps / rollout_time,
    }


def progress_fields(record: dict[str, Any]) -> dict[str, str]:
    cost = record.get("episode/cost", record.get("episode/cost/0", 0.0))
    return {
        "EpRet": f"{record['episode/return']:.1f}",
        "EpCost": f"{cost:.1f}",
        "fps": f"{record.get('time/fps', 0.0):.0f}",
    }


def strip_timing(record: dict[str, Any]) -> dict[str, Any]:
    """A metrics record without wall-clock statistics (for determinism comparisons)."""
    return {k: v for k, v in record.items() if not k.startswith(TIMING_PREFIX)}
