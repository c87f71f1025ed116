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
from typing import Any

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
    algo: str = option("acpo", "algorithm name (see the registry)")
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


def build_algorithm(
    run: RunConfig, algo_config: OnPolicyConfig, obs_dim: int, act_dim: int, num_costs: int
) -> Algorithm:
    cls = get_algorithm(run.algo)
    return cls(algo_config, obs_dim, act_dim, run.num_envs, num_costs, run.seed)


def checkpoint_metadata(run: RunConfig, algo: Algorithm, env: Any) -> dict[str, Any]:
    """Everything needed to rebuild the algorithm (and its policy) from a checkpoint alone."""
    return {
        "run": config_lib.to_dict(run),
        "algorithm": algo.name,
        "algorithm_config": config_lib.to_dict(algo.config),
        "obs_dim": env.obs_dim,
        "act_dim": env.act_dim,
        "cost_names": list(env.cost_names),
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


def train(
    run: RunConfig,
    algo_config: OnPolicyConfig,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Train to ``algo_config.total_steps``; return this call's per-epoch metric records."""
    from safe_sim_bridge.vector import VectorEnv

    run_dir = Path(run.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    env = VectorEnv(run.task, run.num_envs, seed=run.seed, clip_actions=run.clip_actions)
    algo = build_algorithm(run, algo_config, env.obs_dim, env.act_dim, env.num_costs)
    resume_path = latest_checkpoint(run_dir) if run.resume else None
    if resume_path is not None:
        state, _ = checkpoint.load(resume_path)
        algo.load_state_dict(state)
    elif run.resume:
        raise FileNotFoundError(f"--resume: {run_dir} has no checkpoint")
    meta = checkpoint_metadata(run, algo, env)
    checkpoint.write_json_atomic(run_dir / "run.json", {**meta, "task": run.task})
    writer = MetricsWriter(run_dir, run.tensorboard, resume_epoch=algo.epoch)
    total_epochs = algo.core.total_epochs
    steps_per_epoch = algo_config.steps_per_epoch
    bar = None
    if run.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=total_epochs * steps_per_epoch,
            initial=algo.epoch * steps_per_epoch,
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            desc=f"{run.algo} {run.task}",
        )
    records: list[dict[str, Any]] = []
    try:
        while algo.epoch < total_epochs:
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
            stats = algo.update()
            elapsed = time.perf_counter() - start
            stats["time/rollout"] = rollout_time
            stats["time/epoch"] = elapsed
            stats["time/fps"] = steps_per_epoch / elapsed
            stats["time/rollout_fps"] = steps_per_epoch / rollout_time
            record = {"epoch": algo.epoch, **stats}
            writer.write(record)
            records.append(record)
            if algo.epoch % run.checkpoint_every == 0 or algo.epoch == total_epochs:
                save_checkpoint(
                    run_dir, algo, checkpoint_metadata(run, algo, env), run.keep_checkpoints
                )
            if on_epoch is not None:
                on_epoch(record)
            if bar is not None:
                bar.update(algo.epoch * steps_per_epoch - bar.n)
                bar.set_postfix(
                    EpRet=f"{stats['episode/return']:.1f}",
                    EpCost=f"{stats.get('episode/cost', stats.get('episode/cost/0', 0.0)):.1f}",
                    fps=f"{stats['time/fps']:.0f}",
                )
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        env.close()
    return records


def strip_timing(record: dict[str, Any]) -> dict[str, Any]:
    """A metrics record without wall-clock statistics (for determinism comparisons)."""
    return {k: v for k, v in record.items() if not k.startswith(TIMING_PREFIX)}
