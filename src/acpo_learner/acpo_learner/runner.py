"""The offline runner: a plain Python loop that drives a task and an algorithm (no ROS).

One epoch = reset every env (seeded by the epoch index) → ``steps_per_epoch`` env steps with
the stochastic policy → ``update()`` → metrics (JSON lines + TensorBoard) → checkpoint.

Run directory layout::

    run.json                      run and algorithm configuration, task facts
    metrics.jsonl                 one JSON object per epoch (all update() statistics)
    tb/                           TensorBoard event files
    checkpoints/epoch_000012/     tensors.safetensors + state.json (atomic directory rename)
    checkpoints/latest.json       which checkpoint is the newest (atomic file replace)

``resume=True`` continues from ``latest.json`` exactly: the same metrics as an uninterrupted
run with the same seed (timing statistics aside).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from acpo_learner import config as config_lib
from acpo_learner.algos import Algorithm, OnPolicyConfig, get_algorithm
from acpo_learner.config import option, validate
from acpo_learner.core import checkpoint
from acpo_learner.core.buffer import Transition

TIMING_PREFIX = "time/"


@dataclass(frozen=True)
class RunConfig:
    """What to train and where to write it (the algorithm's own flags are separate)."""

    task: str = option("SafetyHalfCheetahVelocity-v1", "registered task id")
    algorithm: str = option("acpo", "algorithm name (see the registry)")
    seed: int = option(0, "seed of networks, sampling, shuffling and env resets", low=0)
    num_envs: int = option(8, "number of vectorised environments N", low=1)
    run_dir: str = option("runs/default", "run directory (created if missing)")
    resume: bool = option(False, "continue from the run directory's latest checkpoint")
    checkpoint_every: int = option(1, "write a checkpoint every this many epochs", low=1)
    keep_checkpoints: int = option(3, "how many recent checkpoints to keep", low=1)
    clip_actions: bool = option(True, "clip scaled actions to the env's bounds")
    progress: bool = option(True, "show a progress bar")
    tensorboard: bool = option(True, "write TensorBoard event files")

    def __post_init__(self) -> None:
        validate(self)


class MetricsWriter:
    """Appends per-epoch statistics to ``metrics.jsonl`` and TensorBoard (only writer)."""

    def __init__(self, run_dir: Path, tensorboard: bool, resume_epoch: int) -> None:
        self.path = run_dir / "metrics.jsonl"
        if self.path.exists():
            # Keep exactly the epochs covered by the checkpoint we resume from.
            kept = [r for r in read_metrics(run_dir) if r["epoch"] <= resume_epoch]
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
            tmp.replace(self.path)
        self.file = open(self.path, "a")
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=None, flush_secs=30)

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
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class TaskSpec(NamedTuple):
    """What a learner needs to know about a task without simulating it."""

    obs_dim: int
    act_dim: int
    cost_names: tuple[str, ...]

    @property
    def num_costs(self) -> int:
        return len(self.cost_names)


def task_spec(task: str) -> TaskSpec:
    """Observation/action sizes and cost names of a registered task (builds one env)."""
    import gymnasium

    import safe_sim_bridge  # noqa: F401  (registers the tasks)

    env = gymnasium.make(task, disable_env_checker=True)
    try:
        return TaskSpec(
            int(np.prod(env.observation_space.shape)),
            int(np.prod(env.action_space.shape)),
            tuple(env.unwrapped.cost_names),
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


def save_checkpoint(run_dir: Path, algo: Algorithm, metadata: dict, keep: int) -> Path:
    ckpt_root = run_dir / "checkpoints"
    name = f"epoch_{algo.epoch:06d}"
    path = checkpoint.save(ckpt_root / name, algo.state_dict(), metadata)
    checkpoint.write_json_atomic(ckpt_root / "latest.json", {"epoch": algo.epoch, "path": name})
    old = sorted(p for p in ckpt_root.glob("epoch_*") if p.is_dir())
    for stale in old[:-keep]:
        shutil.rmtree(stale, ignore_errors=True)
    return path


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    pointer = Path(run_dir) / "checkpoints" / "latest.json"
    if not pointer.exists():
        return None
    return pointer.parent / json.loads(pointer.read_text())["path"]


def load_algorithm(path: str | Path) -> tuple[Algorithm, dict[str, Any]]:
    """Rebuild an algorithm from a checkpoint directory (or a run directory's latest)."""
    path = Path(path)
    if (path / "checkpoints").is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"{path} has no checkpoint")
        path = found
    state, meta = checkpoint.load(path)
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
    algo.load_state_dict(state)
    return algo, meta


class TrainingSession:
    """A run directory and the algorithm trained in it: resume, per-epoch metrics and
    checkpoints. The offline loop (:func:`train`) and the ROS learner node both drive one, so
    they write the same files the same way.

    ``close()`` writes a final checkpoint if the last completed epoch is not on disk yet (e.g.
    after Ctrl-C with ``checkpoint_every > 1``); never one from the middle of an update.
    """

    def __init__(self, run: RunConfig, algo_config: OnPolicyConfig, spec: TaskSpec) -> None:
        self.run, self.spec = run, spec
        self.run_dir = Path(run.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.algo = build_algorithm(run, algo_config, spec.obs_dim, spec.act_dim, spec.num_costs)
        resume_path = latest_checkpoint(self.run_dir) if run.resume else None
        if resume_path is not None:
            state, _ = checkpoint.load(resume_path)
            self.algo.load_state_dict(state)
        elif run.resume:
            raise FileNotFoundError(f"resume: {self.run_dir} has no checkpoint")
        meta = checkpoint_metadata(run, self.algo, spec)
        checkpoint.write_json_atomic(self.run_dir / "run.json", {**meta, "task": run.task})
        self.writer = MetricsWriter(self.run_dir, run.tensorboard, resume_epoch=self.algo.epoch)
        self.saved_epoch = self.algo.epoch
        self.updating = False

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
        """Write the (completed) record and, when due, a checkpoint."""
        self.writer.write(record)
        if self.algo.epoch % self.run.checkpoint_every == 0 or self.done:
            self.save()

    def save(self) -> Path:
        meta = checkpoint_metadata(self.run, self.algo, self.spec)
        path = save_checkpoint(self.run_dir, self.algo, meta, self.run.keep_checkpoints)
        self.saved_epoch = self.algo.epoch
        return path

    def close(self) -> None:
        if not self.updating and self.algo.epoch > self.saved_epoch:
            self.save()
        self.writer.close()


def train(
    run: RunConfig,
    algo_config: OnPolicyConfig,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Train to ``algo_config.total_steps``; return this call's per-epoch metric records."""
    from safe_sim_bridge.vector import VectorEnv

    env = VectorEnv(run.task, run.num_envs, seed=run.seed, clip_actions=run.clip_actions)
    session = TrainingSession(run, algo_config, TaskSpec(env.obs_dim, env.act_dim, env.cost_names))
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
    records: list[dict[str, Any]] = []
    try:
        while not session.done:
            start = time.perf_counter()
            obs = env.reset_epoch(algo.epoch)
            steps = 0
            while not algo.epoch_ready:
                action, logp = algo.act(obs)
                out = env.step(action)
                algo.record(
                    Transition(
                        obs=obs,
                        action=action,
                        logp=logp,
                        reward=out.reward,
                        cost=out.cost,
                        terminated=out.terminated,
                        truncated=out.truncated,
                        next_obs=out.next_obs,
                    )
                )
                obs = out.obs
                steps += run.num_envs
                if bar is not None and steps % 1000 < run.num_envs:
                    bar.update(steps - bar.n + algo.epoch * steps_per_epoch)
            rollout_time = time.perf_counter() - start
            record = session.update()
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
        if bar is not None:
            bar.close()
        session.close()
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
