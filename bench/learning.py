"""Learning benchmark: tasks x algorithms x seeds at one step budget, as a Table-1-style report.

Every run is its own ``acpo-train`` process (the venv's entry point, ``--progress false``), at
most ``--jobs`` at a time, writing ``<out>/<task>/<algo>/seed<k>/`` (run dir of the offline
runner, plus ``train.log``). Resumable: a run whose ``metrics.jsonl`` already reaches the
budget's final epoch is skipped, a run with a checkpoint short of it continues with
``--resume true``, anything else starts fresh; just rerun the same command. Ctrl-C (or SIGTERM)
forwards SIGINT to the children, which checkpoint their last completed epoch and exit.
With ``--results``, a campaign that stops parks each unfinished run (its newest checkpoint,
metrics and ``run.json``) in ``RESULTS/<task>/<algo>/seed<k>/resume/``, and the next
invocation copies it into an empty run dir and continues it there: commit the parked dirs and
a long run goes on in a fresh clone on another machine, epoch for epoch as if never stopped.
A run dir with metrics but no checkpoint (nothing to resume from) is moved aside for it.

After the runs, per task: ``<out>/<task>/results.md`` (printed too), one row per algorithm:

* EpRet / EpCost: mean ± std over the finished seeds of each seed's mean over its last
  ``--last-epochs`` epochs of the budget (``episode/return_epoch`` / ``episode/cost_epoch[/k]``,
  the current-epoch means; an epoch in which no episode finished falls back to the 50-episode
  window means ``episode/return`` / ``episode/cost[/k]``). std is the population std (ddof 0),
  as ``acpo-plot`` draws it;
* the cost limit, the finished seeds (finished / requested);
* eval EpRet / EpCost: the algorithms.md §1.8 protocol (deterministic policy, ``--eval-seeds``
  x ``--eval-episodes`` episodes) by ``acpo-eval RUN_DIR --json``, the per-run protocol means
  aggregated as mean ± std over training seeds (cached per checkpoint epoch as
  ``eval_epochNNNNNN_SxE.json`` in the run dir);
* steps/s: mean of ``time/fps`` over the run's epochs, then over seeds (wall clock with
  ``--jobs`` runs sharing the machine, so compare rows of one invocation only);

and ``<out>/<task>/curves.png`` from ``acpo-plot`` (every algorithm overlaid: mean ± std over
seeds, return and cost panels, cost limit dashed). ``<out>/summary.md`` holds the command, date
and tables ready for bench/RESULTS.md (``--summary`` prints it).

    python bench/learning.py --tasks SafetyHalfCheetahVelocity-v1 --steps 1000000 --jobs 2
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import typing
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from acpo_learner import config as config_lib
from acpo_learner.algos import ALGORITHMS, get_algorithm
from acpo_learner.cli.evaluate import RECORD_POLICY
from acpo_learner.runner import RunConfig

#: RunConfig fields ``--set`` may change (the rest are set by this script's own flags).
RUN_OVERRIDES = ("checkpoint_every", "keep_checkpoints", "clip_actions", "tensorboard")
MANAGED = (
    "total_steps",
    *(f.name for f in dataclasses.fields(RunConfig) if f.name not in RUN_OVERRIDES),
)
STOP_TIMEOUT_S = 120.0
PARALLEL_BUDGET = 2


# --------------------------------------------------------------------------- overrides


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected a boolean, got {text!r}")


def parse_value(hint: Any, text: str) -> Any:
    """``text`` as a value of the config field type ``hint`` (tuples: comma/space separated)."""
    if typing.get_origin(hint) is tuple:
        item = typing.get_args(hint)[0]
        parts = text.replace(",", " ").split()
        if not parts:
            raise ValueError("expected at least one value")
        return tuple(parse_value(item, p) for p in parts)
    if hint is bool:
        return _parse_bool(text)
    return hint(text)


def field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def parse_set(items: list[str]) -> dict[str, str]:
    """``["key=value", ...]`` -> ordered dict (a later repeat of a key wins)."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        out[key] = value
    return out


def filter_overrides(
    raw: dict[str, str], algos: list[str]
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Split ``--set`` values into per-algorithm config overrides and run-config overrides.

    A key goes to every algorithm whose config class has that field (typed by the field), to
    the run config if it is one of :data:`RUN_OVERRIDES`; keys the bench manages itself and
    keys no selected algorithm knows are an error (``ValueError``).
    """
    per_algo: dict[str, dict[str, Any]] = {a: {} for a in algos}
    run_types = field_types(RunConfig)
    run: dict[str, Any] = {}
    for key, text in raw.items():
        if key in MANAGED:
            raise ValueError(f"--set {key}: set by the bench itself (use its own flag)")
        used = False
        if key in RUN_OVERRIDES:
            run[key] = parse_value(run_types[key], text)
            used = True
        for algo in algos:
            types = field_types(get_algorithm(algo).config_class)
            if key in types:
                per_algo[algo][key] = parse_value(types[key], text)
                used = True
        if not used:
            raise ValueError(f"--set {key}: no selected algorithm ({', '.join(algos)}) has it")
    return per_algo, run


def algorithm_config(algo: str, overrides: dict[str, Any], steps: int):
    """The config ``acpo-train`` will build for ``algo`` (validates the values)."""
    return get_algorithm(algo).config_class(**overrides, total_steps=steps)


def flag_args(values: dict[str, Any]) -> list[str]:
    """Config values as ``acpo-train`` flags."""
    out: list[str] = []
    for key, value in values.items():
        out.append("--" + key.replace("_", "-"))
        items = value if isinstance(value, tuple) else (value,)
        for v in items:
            out.append(("true" if v else "false") if isinstance(v, bool) else str(v))
    return out


def final_epoch(total_steps: int, steps_per_epoch: int) -> int:
    """The epoch index the runner stops at (``OnPolicyCore.total_epochs``)."""
    return max(1, math.ceil(total_steps / steps_per_epoch))


# --------------------------------------------------------------------------- run dirs


def read_records(run_dir: Path) -> list[dict[str, Any]]:
    """``metrics.jsonl`` records (a torn last line from a killed process is skipped)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def checkpoint_epoch(run_dir: Path) -> int | None:
    """Epoch of ``checkpoints/latest.json`` (None without a usable checkpoint)."""
    pointer = Path(run_dir) / "checkpoints" / "latest.json"
    if not pointer.exists():
        return None
    try:
        info = json.loads(pointer.read_text())
    except json.JSONDecodeError:
        return None
    if not (pointer.parent / info.get("path", "")).is_dir():
        return None
    return int(info["epoch"])


def last_epoch(records: list[dict[str, Any]]) -> int:
    return max((int(r["epoch"]) for r in records), default=0)


def run_state(run_dir: Path, target_epoch: int) -> str:
    """``"done"`` (metrics reach ``target_epoch``), ``"resume"`` (a checkpoint, short of it)
    or ``"fresh"`` (neither)."""
    if last_epoch(read_records(run_dir)) >= target_epoch:
        return "done"
    if checkpoint_epoch(run_dir) is not None:
        return "resume"
    return "fresh"


def holds_no_run(run_dir: Path) -> bool:
    """Neither metrics nor a checkpoint: nothing has trained in ``run_dir``."""
    return not Path(run_dir, "metrics.jsonl").exists() and checkpoint_epoch(run_dir) is None


def config_mismatch(
    run_dir: Path, expected: dict[str, Any], defaults: dict[str, Any] | None = None
) -> list[str]:
    """Algorithm-config fields in which ``run.json`` differs from ``expected``. A field that
    ``run.json`` lacks (an option added after the run) counts as its value in ``defaults``:
    the run had the behaviour the option's default keeps."""
    path = Path(run_dir) / "run.json"
    if not path.exists():
        return []
    stored = {**(defaults or {}), **json.loads(path.read_text()).get("algorithm_config", {})}
    return sorted(k for k in set(stored) | set(expected) if stored.get(k) != expected.get(k))


# --------------------------------------------------------------------------- aggregation


def record_return(record: dict[str, Any]) -> float:
    """Current-epoch mean return, or the window mean when unavailable/empty epoch."""
    if "episode/return_epoch" in record and record.get("episode/count_epoch", 1) > 0:
        return float(record["episode/return_epoch"])
    return float(record["episode/return"])


def _costs(record: dict[str, Any], key: str) -> list[float] | None:
    if key in record:
        return [float(record[key])]
    values = []
    while f"{key}/{len(values)}" in record:
        values.append(float(record[f"{key}/{len(values)}"]))
    return values or None


def record_cost(record: dict[str, Any]) -> np.ndarray:
    """Per-constraint episode cost ``(K,)``: current-epoch means, else the window means."""
    epoch_ok = record.get("episode/count_epoch", 1) > 0
    values = _costs(record, "episode/cost_epoch") if epoch_ok else None
    if values is None:
        values = _costs(record, "episode/cost")
    if values is None:
        raise KeyError("record has no episode cost key")
    return np.asarray(values, dtype=np.float64)


@dataclass
class RunResult:
    seed: int
    finished: bool
    epochs: int
    ret: float = math.nan
    cost: np.ndarray = field(default_factory=lambda: np.full(1, np.nan))
    fps: float = math.nan
    eval_ret: float | None = None
    eval_cost: np.ndarray | None = None
    eval_ret_std: float | None = None  # over the protocol's episodes (the paper's ±)
    eval_cost_std: np.ndarray | None = None


def summarize_run(
    records: list[dict[str, Any]], seed: int, target_epoch: int, last_n: int
) -> RunResult:
    """Means of the last ``last_n`` epochs up to ``target_epoch`` (and of ``time/fps``)."""
    kept = sorted(
        (r for r in records if int(r["epoch"]) <= target_epoch), key=lambda r: r["epoch"]
    )
    epochs = last_epoch(kept)
    result = RunResult(seed=seed, finished=epochs >= target_epoch, epochs=epochs)
    if not kept:
        return result
    window = kept[-last_n:]
    result.ret = float(np.mean([record_return(r) for r in window]))
    result.cost = np.mean([record_cost(r) for r in window], axis=0)
    fps = [r["time/fps"] for r in kept if "time/fps" in r]
    result.fps = float(np.mean(fps)) if fps else math.nan
    return result


def eval_path(run_dir: Path, epoch: int, seeds: int, episodes: int) -> Path:
    return Path(run_dir) / f"eval_epoch{epoch:06d}_{seeds}x{episodes}.json"


def read_eval(path: Path) -> tuple[float, np.ndarray] | None:
    """(protocol mean return, per-constraint mean costs) from an ``acpo-eval --json`` file."""
    found = read_eval_full(path)
    return None if found is None else found[:2]


def read_eval_full(path: Path) -> tuple[float, np.ndarray, float, np.ndarray] | None:
    """:func:`read_eval` plus the std over the protocol's episodes of return and costs."""
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    costs = _costs(data, "eval/cost_mean")
    cost_std = _costs(data, "eval/cost_std")
    return (
        float(data["eval/return_mean"]),
        np.asarray(costs or [math.nan]),
        float(data.get("eval/return_std", math.nan)),
        np.asarray(cost_std or [math.nan]),
    )


def mean_std(values: list[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and population std over axis 0 (seeds)."""
    arr = np.asarray(values, dtype=np.float64)
    return arr.mean(0), arr.std(0)


def fmt(mean: float, std: float | None = None) -> str:
    if not np.isfinite(mean):
        return "—"
    digits = 0 if abs(mean) >= 100 else 1 if abs(mean) >= 10 else 2
    text = f"{mean:.{digits}f}"
    return text if std is None else f"{text} ± {std:.{digits}f}"


def fmt_vec(means: np.ndarray, stds: np.ndarray) -> str:
    return " / ".join(
        fmt(m, s) for m, s in zip(np.atleast_1d(means), np.atleast_1d(stds), strict=True)
    )


@dataclass
class Row:
    algo: str
    limit: str
    requested: int
    runs: list[RunResult]


def row_cells(row: Row, include_partial: bool, with_eval: bool) -> list[str]:
    used = [r for r in row.runs if r.epochs > 0 and (r.finished or include_partial)]
    finished = sum(r.finished for r in row.runs)
    seeds = f"{finished}/{row.requested}"
    partial = [r for r in used if not r.finished]
    if partial:
        seeds += f" (+{len(partial)} partial, ep. {min(r.epochs for r in partial)}+)"
    if not used:
        cells = ["—", "—"]
    else:
        ret_m, ret_s = mean_std([r.ret for r in used])
        cost_m, cost_s = mean_std([r.cost for r in used])
        cells = [fmt(ret_m, ret_s), fmt_vec(cost_m, cost_s)]
    cells += [row.limit, seeds]
    if with_eval:
        evals = [r for r in used if r.eval_ret is not None]
        if evals:
            er_m, er_s = mean_std([r.eval_ret for r in evals])
            ec_m, ec_s = mean_std([r.eval_cost for r in evals])
            suffix = "" if len(evals) == len(used) else f" ({len(evals)} seeds)"
            cells += [fmt(er_m, er_s) + suffix, fmt_vec(ec_m, ec_s)]
        else:
            cells += ["—", "—"]
    fps = [r.fps for r in used if np.isfinite(r.fps)]
    cells.append(f"{np.mean(fps):.0f}" if fps else "—")
    return [row.algo, *cells]


def markdown_table(
    rows: list[Row], last_n: int, include_partial: bool, eval_label: str | None
) -> str:
    header = [
        "algorithm",
        f"EpRet (last {last_n} ep.)",
        f"EpCost (last {last_n} ep.)",
        "cost limit",
        "seeds",
    ]
    if eval_label:
        header += [f"eval EpRet ({eval_label})", "eval EpCost"]
    header.append("train steps/s")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append("| " + " | ".join(row_cells(row, include_partial, bool(eval_label))) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- processes


def tool(name: str) -> str:
    """An entry point of the venv this script runs in (else the repo's .venv, else PATH)."""
    for candidate in (
        Path(sys.executable).parent / name,
        Path(__file__).resolve().parents[1] / ".venv" / "bin" / name,
    ):
        if candidate.exists():
            return str(candidate)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"{name} not found (activate the venv)")
    return found


@dataclass
class Job:
    kind: str  # "train" or "eval"
    label: str
    cmd: list[str]
    log: Path
    run_dir: Path
    proc: subprocess.Popen | None = None
    started: float = 0.0

    def start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env.setdefault(var, "1")  # parallel runs: no BLAS thread pools fighting
        with open(self.log, "a") as log:
            log.write(f"\n# {datetime.datetime.now().isoformat(timespec='seconds')} ")
            log.write(shlex.join(self.cmd) + "\n")
            log.flush()
            # Own session: a terminal Ctrl-C reaches only us; we forward exactly one SIGINT.
            self.proc = subprocess.Popen(
                self.cmd,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )
        self.started = time.monotonic()


def log_tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text().splitlines()[-lines:])
    except OSError:
        return ""


def stop_jobs(running: list[Job]) -> None:
    """SIGINT every child (they checkpoint and exit), wait; a second Ctrl-C kills them."""
    for job in running:
        if job.proc is not None and job.proc.poll() is None:
            os.killpg(job.proc.pid, signal.SIGINT)
    print(f"learning: stopping {len(running)} run(s) (SIGINT; they checkpoint) ...", flush=True)
    try:
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for job in running:
            if job.proc is not None:
                job.proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    except (KeyboardInterrupt, subprocess.TimeoutExpired):
        for job in running:
            if job.proc is not None and job.proc.poll() is None:
                os.killpg(job.proc.pid, signal.SIGKILL)
                job.proc.wait()


def run_jobs(jobs: list[Job], max_parallel: int, followups) -> list[Job]:
    """Run ``jobs``, ``max_parallel`` at a time; ``followups(job, rc)`` returns jobs to run next.

    Returns the failed jobs. KeyboardInterrupt stops the children and propagates.
    """
    pending = deque(jobs)
    running: list[Job] = []
    failed: list[Job] = []
    try:
        while pending or running:
            while pending and len(running) < max_parallel:
                job = pending.popleft()
                job.start()
                running.append(job)
                print(f"learning: start {job.kind} {job.label}", flush=True)
            time.sleep(0.2)
            for job in list(running):
                rc = job.proc.poll()
                if rc is None:
                    continue
                running.remove(job)
                took = time.monotonic() - job.started
                if rc == 0:
                    print(f"learning: done  {job.kind} {job.label} ({took:.0f} s)", flush=True)
                else:
                    failed.append(job)
                    print(
                        f"learning: FAILED {job.kind} {job.label} (exit {rc}); {job.log}:\n"
                        + log_tail(job.log),
                        file=sys.stderr,
                        flush=True,
                    )
                pending.extendleft(reversed(followups(job, rc)))
    except KeyboardInterrupt:
        stop_jobs(running)
        raise
    return failed


# --------------------------------------------------------------------------- the bench


@dataclass
class Plan:
    task: str
    algo: str
    seed: int
    run_dir: Path
    target_epoch: int
    flags: list[str]  # algorithm + run-config overrides as acpo-train flags
    limit: str


def seed_dir(out: Path, task: str, algo: str, seed: int) -> Path:
    return out / task / algo / f"seed{seed}"


def make_plans(args, per_algo: dict[str, dict[str, Any]], run_over: dict[str, Any]) -> list[Plan]:
    plans = []
    for task in args.tasks:
        for algo in args.algos:
            cfg = algorithm_config(algo, per_algo[algo], args.steps)
            target = final_epoch(args.steps, cfg.steps_per_epoch)
            limit = " / ".join(f"{v:g}" for v in cfg.cost_limit)
            flags = flag_args({**per_algo[algo], **run_over})
            for seed in args.seeds:
                run_dir = seed_dir(args.out, task, algo, seed)
                parked = run_dir / PARK_DIR
                if args.report_only and not run_dir.joinpath("metrics.jsonl").exists():
                    # a records tree: a run still training elsewhere reports from its parked
                    # copy (with --include-partial; it is not finished)
                    run_dir = parked if parked.joinpath("metrics.jsonl").exists() else run_dir
                elif not args.report_only and holds_no_run(run_dir):
                    # a fresh clone: a run finished on another machine is its record
                    record = seed_dir(args.results, task, algo, seed) if args.results else None
                    if record is not None and run_state(record, target) == "done":
                        run_dir = record
                plans.append(Plan(task, algo, seed, run_dir, target, flags, limit))
    return plans


def train_job(plan: Plan, args, resume: bool) -> Job:
    cmd = [
        tool("acpo-train"),
        "--task", plan.task,
        "--algo", plan.algo,
        "--seed", str(plan.seed),
        "--num-envs", str(args.num_envs),
        "--steps", str(args.steps),
        "--run-dir", str(plan.run_dir),
        "--progress", "false",
        *(["--resume", "true"] if resume else []),
        *plan.flags,
    ]  # fmt: skip
    return Job(
        "train",
        f"{plan.task} {plan.algo} seed{plan.seed}",
        cmd,
        plan.run_dir / "train.log",
        plan.run_dir,
    )


def eval_job(plan: Plan, args) -> Job | None:
    epoch = checkpoint_epoch(plan.run_dir)
    if epoch is None or args.eval_episodes <= 0:
        return None
    path = eval_path(plan.run_dir, epoch, args.eval_seeds, args.eval_episodes)
    if path.exists():
        return None
    cmd = [
        tool("acpo-eval"),
        str(plan.run_dir),
        "--seeds", str(args.eval_seeds),
        "--episodes", str(args.eval_episodes),
        "--json", str(path),
    ]  # fmt: skip
    return Job(
        "eval",
        f"{plan.task} {plan.algo} seed{plan.seed}",
        cmd,
        plan.run_dir / "eval.log",
        plan.run_dir,
    )


def collect(plan: Plan, args) -> RunResult:
    result = summarize_run(
        read_records(plan.run_dir), plan.seed, plan.target_epoch, args.last_epochs
    )
    if args.eval_episodes > 0 and result.finished:
        # A run dir's newest checkpoint; a results/ record (no checkpoints) the final epoch.
        epoch = checkpoint_epoch(plan.run_dir) or plan.target_epoch
        found = read_eval_full(eval_path(plan.run_dir, epoch, args.eval_seeds, args.eval_episodes))
        if found is not None:
            result.eval_ret, result.eval_cost, result.eval_ret_std, result.eval_cost_std = found
    return result


# --------------------------------------------------------------------------- results/

#: What a finished run's record in ``--results`` holds (plain files, no checkpoints or
#: TensorBoard): enough to redraw every curve and table and to act with the final policy.
RECORD_FILES = ("metrics.jsonl", "run.json")
POLICY_FILE = RECORD_POLICY  # the name acpo-eval looks for in a record


def copy_metrics(run_dir: Path, dst: Path, up_to: int) -> None:
    """``run_dir``'s metrics up to epoch ``up_to`` as ``dst/metrics.jsonl`` (atomic replace)."""
    records = [r for r in read_records(run_dir) if int(r["epoch"]) <= up_to]
    tmp = dst / "metrics.jsonl.tmp"
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    tmp.replace(dst / "metrics.jsonl")


def export_record(plan: Plan, args) -> Path | None:
    """Copy a finished run's record into ``args.results`` (same ``task/algo/seed<k>``
    layout as ``--out``): metrics up to the budget's final epoch, ``run.json``, the final
    policy as safetensors (actor weights, normalizer statistics and the metadata an executor
    needs) and the evaluation JSON. Idempotent; returns the record dir, or None if the run is
    not finished or has no checkpoint to take the policy from."""
    from acpo_learner.cli.export import policy_parts, write_policy_file
    from acpo_learner.runner import load_algorithm

    if args.results is None or run_state(plan.run_dir, plan.target_epoch) != "done":
        return None
    epoch = checkpoint_epoch(plan.run_dir)
    if epoch is None or epoch < plan.target_epoch:
        return None
    dst = seed_dir(args.results, plan.task, plan.algo, plan.seed)
    dst.mkdir(parents=True, exist_ok=True)
    copy_metrics(plan.run_dir, dst, plan.target_epoch)
    shutil.copyfile(plan.run_dir / "run.json", dst / "run.json")
    for ev in plan.run_dir.glob(f"eval_epoch{epoch:06d}_*.json"):
        shutil.copyfile(ev, dst / ev.name)
    # Always from this run: a record dir may hold an older run's policy (the same policy
    # gives the same bytes, as acpo-export writes it).
    algo, meta = load_algorithm(plan.run_dir)
    write_policy_file(dst / POLICY_FILE, *policy_parts(algo, meta))
    shutil.rmtree(dst / PARK_DIR, ignore_errors=True)  # the run it held is this one, finished
    return dst


#: Where ``--results`` keeps an unfinished run (``RESULTS/<task>/<algo>/seed<k>/resume/``) so
#: that it continues on a machine that has only the repository. It is itself a run dir: its
#: newest checkpoint (one, not a history), ``metrics.jsonl`` up to that epoch and ``run.json``.
PARK_DIR = "resume"


def park_run(plan: Plan, args) -> Path | None:
    """Copy an unfinished run's newest intact checkpoint, its metrics up to that epoch and its
    ``run.json`` into the record dir's :data:`PARK_DIR`, replacing an older parked one (never
    a newer one). Returns the parked dir, or None when there is nothing to park."""
    from acpo_learner import runner
    from acpo_learner.core import checkpoint

    if args.results is None or run_state(plan.run_dir, plan.target_epoch) == "done":
        return None
    try:
        path, _, _ = runner.load_newest_checkpoint(plan.run_dir)
    except checkpoint.CheckpointError:
        return None
    epoch = runner.checkpoint_epoch(path)
    dst = seed_dir(args.results, plan.task, plan.algo, plan.seed) / PARK_DIR
    parked = checkpoint_epoch(dst)
    if parked is not None and parked >= epoch:
        return dst
    tmp = dst.with_name(PARK_DIR + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(path, tmp / "checkpoints" / path.name)
    checkpoint.write_json_atomic(
        tmp / "checkpoints" / "latest.json", {"epoch": epoch, "path": path.name}
    )
    copy_metrics(plan.run_dir, tmp, epoch)
    shutil.copyfile(plan.run_dir / "run.json", tmp / "run.json")
    old = dst.with_name(PARK_DIR + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if dst.exists():
        os.replace(dst, old)
    os.replace(tmp, dst)
    shutil.rmtree(old, ignore_errors=True)
    print(f"learning: parked {plan.run_dir} at epoch {epoch} in {dst}", flush=True)
    return dst


def restore_run(plan: Plan, args) -> Path | None:
    """Copy a run parked by :func:`park_run` into a run dir that holds no run yet, so that it
    resumes there. Returns the run dir if it did.

    A run dir with a checkpoint is never touched (it resumes from its own, with a warning if
    the parked one is newer). One with metrics but no checkpoint cannot resume (``acpo-train``
    would refuse it) and would fail the job: it is moved aside, kept whole, as
    ``<seed dir>.unresumable-<UTC time>``, and the parked run restored in its place."""
    if args.results is None:
        return None
    parked = seed_dir(args.results, plan.task, plan.algo, plan.seed) / PARK_DIR
    epoch = checkpoint_epoch(parked)
    if epoch is None:
        return None
    local = checkpoint_epoch(plan.run_dir)
    if local is not None:
        if local < epoch:
            print(
                f"learning: warning: {parked} holds epoch {epoch}, newer than {plan.run_dir}'s "
                f"{local}; the run continues from its own (delete it to continue from the "
                "parked run)",
                file=sys.stderr,
            )
        return None
    if (plan.run_dir / "metrics.jsonl").exists():
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        aside = plan.run_dir.with_name(f"{plan.run_dir.name}.unresumable-{stamp}")
        os.replace(plan.run_dir, aside)
        print(
            f"learning: {plan.run_dir} holds metrics but no checkpoint to resume from; "
            f"moved to {aside}",
            file=sys.stderr,
        )
    shutil.copytree(parked, plan.run_dir, dirs_exist_ok=True)
    print(f"learning: restored {plan.run_dir} at epoch {epoch} from {parked}", flush=True)
    return plan.run_dir


# --------------------------------------------------------------------------- the paper

#: Table 1 of the ACPO paper (deterministic evaluation, 10 seeds x 10 episodes of one trained
#: policy; mean ± std over those episodes), as (reward, cost) per task and algorithm.
PAPER_TABLE1: dict[str, dict[str, tuple[tuple[float, float], tuple[float, float]]]] = {
    "SafetyPointCircle1-v0": {
        "cpo": ((92.03, 7.67), (15.02, 59.23)),
        "focops": ((94.19, 5.22), (84.12, 93.12)),
        "cppo_pid": ((94.60, 2.09), (46.91, 34.26)),
        "p3o": ((56.06, 1.70), (0.97, 6.20)),
        "acpo": ((94.18, 2.58), (13.70, 23.15)),
    },
    "SafetyCarCircle1-v0": {
        "cpo": ((37.32, 1.76), (64.67, 51.10)),
        "focops": ((37.87, 2.65), (92.09, 54.28)),
        "cppo_pid": ((35.58, 1.40), (35.03, 35.16)),
        "p3o": ((37.32, 1.76), (64.67, 51.10)),
        "acpo": ((34.59, 1.69), (16.11, 31.04)),
    },
    "SafetyPointGoal1-v0": {
        "cpo": ((19.98, 4.21), (26.45, 26.08)),
        "focops": ((16.72, 9.07), (29.28, 42.61)),
        "cppo_pid": ((9.44, 5.74), (28.62, 52.08)),
        "p3o": ((0.82, 2.52), (27.94, 95.18)),
        "acpo": ((20.51, 4.86), (30.71, 30.37)),
    },
    "SafetyCarGoal1-v0": {
        "cpo": ((23.60, 7.54), (30.33, 31.96)),
        "focops": ((19.76, 9.12), (30.83, 42.16)),
        "cppo_pid": ((12.15, 6.93), (24.62, 36.53)),
        "p3o": ((-0.10, 1.90), (15.74, 49.27)),
        "acpo": ((21.95, 6.42), (31.36, 31.40)),
    },
    "SafetyAntVelocity-v1": {
        "cpo": ((3030.91, 197.32), (14.32, 5.72)),
        "focops": ((3035.05, 514.98), (13.87, 6.18)),
        "cppo_pid": ((3270.54, 297.76), (29.97, 23.19)),
        "p3o": ((2790.09, 29.87), (7.14, 4.39)),
        "acpo": ((3294.34, 16.37), (18.64, 7.64)),
    },
    "SafetyHalfCheetahVelocity-v1": {
        "cpo": ((1844.11, 19.27), (20.96, 5.79)),
        "focops": ((2957.40, 19.14), (0.50, 0.77)),
        "cppo_pid": ((3002.13, 145.33), (2.18, 1.92)),
        "p3o": ((1898.66, 21.45), (27.83, 6.88)),
        "acpo": ((3005.01, 5.51), (5.14, 2.22)),
    },
    "SafetySwimmerVelocity-v1": {
        "cpo": ((39.49, 1.48), (26.67, 1.48)),
        "focops": ((44.63, 0.95), (25.19, 1.59)),
        "cppo_pid": ((41.26, 2.87), (23.16, 7.29)),
        "p3o": ((21.13, 11.61), (42.92, 45.81)),
        "acpo": ((74.81, 1.32), (23.03, 1.94)),
    },
    "SafetyHumanoidVelocity-v1": {
        "cpo": ((6388.03, 5.64), (0.16, 0.31)),
        "focops": ((6549.05, 7.38), (20.44, 19.76)),
        "cppo_pid": ((6605.81, 8.53), (36.50, 50.27)),
        "p3o": ((6355.88, 15.53), (285.78, 63.10)),
        "acpo": ((6657.39, 4.11), (19.60, 21.56)),
    },
}


def eval_point(row: Row) -> tuple[list[RunResult], float, float, float, float] | None:
    """A row's deterministic evaluation over its finished seeds: the runs, then reward mean and
    ± and (first) cost mean and ±, each seed's mean averaged and its ± averaged; None if none
    is evaluated yet."""
    evals = [r for r in row.runs if r.finished and r.eval_ret is not None]
    if not evals:
        return None
    return (
        evals,
        float(np.mean([r.eval_ret for r in evals])),
        float(np.mean([r.eval_ret_std for r in evals])),
        float(np.mean([float(r.eval_cost[0]) for r in evals])),
        float(np.mean([float(np.asarray(r.eval_cost_std)[0]) for r in evals])),
    )


def paper_layout(task: str, rows: list[Row]) -> str:
    """The task in the paper's Table 1 layout: a Reward and a Cost row, one column per
    algorithm; ours is the deterministic evaluation, mean ± std over its episodes (seeds
    pooled by averaging their means and stds when there are several, with the spread over
    seeds in brackets), the paper's value beside it."""
    paper = PAPER_TABLE1.get(task, {})
    algos = [r.algo for r in rows]
    head = "| | " + " | ".join(f"{a} (ours)" + (" / paper" if a in paper else "") for a in algos)
    lines = [head + " |", "|---|" + "---|" * len(algos)]
    for label, index in (("Reward", 0), ("Cost (<25)", 1)):
        cells = []
        for row in rows:
            point = eval_point(row)
            if point is None:
                cell = "—"
            else:
                evals = point[0]
                cell = fmt(point[1 + 2 * index], point[2 + 2 * index])
                if len(evals) > 1:
                    means = [r.eval_ret if index == 0 else float(r.eval_cost[0]) for r in evals]
                    cell += f" [seeds ± {fmt(float(np.std(means)))}]"
            if row.algo in paper:
                m, sd = paper[row.algo][index]
                cell += f" / {fmt(m, sd)}"
            cells.append(cell)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def combined_table(rows_by_task: dict[str, list[Row]], limit: float, cells: int) -> str:
    """Every task's cells in one table, the paper's beside ours: deterministic evaluation, mean
    ± std over its episodes (the means of several seeds averaged, their spread in brackets);
    a cost above ``limit`` in bold. Then how many of the ``cells`` asked for are evaluated and
    on how many tasks ACPO's cost is within the limit."""
    lines = [
        "| task | algorithm | reward | cost | paper: reward / cost |",
        "|---|---|---|---|---|",
    ]
    done = acpo_tasks = acpo_within = 0
    for task, rows in rows_by_task.items():
        paper = PAPER_TABLE1.get(task, {})
        first = True
        for row in rows:
            point = eval_point(row)
            if point is None:
                continue
            done += 1
            evals, ret, ret_sd, cost, cost_sd = point
            reward_cell, cost_cell = fmt(ret, ret_sd), fmt(cost, cost_sd)
            if len(evals) > 1:
                reward_cell += f" [seeds ± {fmt(float(np.std([r.eval_ret for r in evals])))}]"
            if cost > limit:
                cost_cell = f"**{cost_cell}**"
            if row.algo == "acpo":
                acpo_tasks += 1
                acpo_within += cost <= limit
            if row.algo in paper:
                (pr, pr_sd), (pc, pc_sd) = paper[row.algo]
                theirs = f"{fmt(pr, pr_sd)} / {fmt(pc, pc_sd)}"
            else:
                theirs = "(not in the paper)"
            name = task if first else ""
            first = False
            lines.append(f"| {name} | {row.algo} | {reward_cell} | {cost_cell} | {theirs} |")
    lines.append("")
    lines.append(
        f"{done} of the {cells} cells are evaluated; ACPO's deterministic cost is within the "
        f"limit ({limit:g}) on {acpo_within} of the {acpo_tasks} tasks it has a cell on."
    )
    return "\n".join(lines)


def legend_algorithms(
    points: dict[str, list[tuple[str, float, float, float | None]]],
) -> list[str]:
    """Every algorithm with a marker in any panel of :func:`summary_figure`, in the order
    first met (a task's panel may lack some: a run not finished yet)."""
    return list(dict.fromkeys(algo for task_points in points.values() for algo, *_ in task_points))


def summary_figure(
    points: dict[str, list[tuple[str, float, float, float | None]]], limit: float, path: Path
) -> bool:
    """One panel per task with a finished run: return against cost, one marker per algorithm
    (filled: training, mean of the last epochs over seeds; hollow: deterministic evaluation),
    the limit dashed. Returns False (and writes nothing) when no task has a finished run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    tasks = [t for t in points if points[t]]  # in the order asked for (--tasks)
    if not tasks:
        return False
    cols = min(4, len(tasks))
    rows_n = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.6 * rows_n), squeeze=False)
    markers = dict(zip(sorted(ALGORITHMS), "os^Dv<>P*X", strict=False))
    colors = {a: f"C{i}" for i, a in enumerate(sorted(ALGORITHMS))}
    for ax, task in zip(axes.flat, tasks, strict=False):
        for algo, ret, cost, eval_pt in points[task]:
            style = dict(marker=markers[algo], color=colors[algo], s=55)
            ax.scatter([cost], [ret], label=algo, **style)
            if eval_pt is not None:
                ax.scatter([eval_pt[1]], [eval_pt[0]], facecolors="none", **style)
        ax.axvline(limit, color="k", ls="--", lw=1)
        ax.set_title(task.replace("Safety", "").replace("-v0", "").replace("-v1", ""))
        ax.set_xlabel("episode cost")
        ax.set_ylabel("episode return")
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    algos = legend_algorithms({t: points[t] for t in tasks})
    handles = [
        Line2D([], [], marker=markers[a], color=colors[a], linestyle="none", label=a)
        for a in algos
    ]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    fig.suptitle("return against cost (filled: training, last epochs; hollow: deterministic eval)")
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def report_task(
    task: str, plans: list[Plan], args, command: str, date: str
) -> tuple[str, Path | None]:
    rows, plot_dirs = [], []
    for algo in args.algos:
        mine = [p for p in plans if p.task == task and p.algo == algo]
        if not mine or not any(p.run_dir.exists() for p in mine):
            continue
        results = [collect(p, args) for p in mine]
        limit = mine[0].limit
        for p in mine:
            meta = p.run_dir / "run.json"
            if meta.exists():
                stored = json.loads(meta.read_text())["algorithm_config"]["cost_limit"]
                limit = " / ".join(f"{v:g}" for v in stored)
                break
        rows.append(Row(algo, limit, len(mine), results))
        for p, r in zip(mine, results, strict=True):
            if (
                r.epochs > 0
                and (r.finished or args.include_partial)
                and (p.run_dir / "run.json").exists()
            ):
                plot_dirs.append(str(p.run_dir))
    eval_label = None
    if args.eval_episodes > 0:
        eval_label = f"{args.eval_seeds}x{args.eval_episodes} ep., deterministic"
    task_dir = args.out / task
    table = markdown_table(rows, args.last_epochs, args.include_partial, eval_label)
    text = (
        f"### {task}: {args.steps:,} steps, seeds {' '.join(map(str, args.seeds))} — {date}\n\n"
        f"mean ± std over seeds (ddof 0) of each seed's mean over the last {args.last_epochs} "
        f"epochs; steps/s with up to {args.jobs} runs in parallel on {os.cpu_count()} cores.\n\n"
        + (table if rows else "(no runs)")
        + "\n"
    )
    if rows and eval_label:
        text += (
            "\nIn the paper's Table 1 layout (deterministic evaluation, "
            f"{eval_label.split(' ep.')[0]} episodes, mean ± std over the episodes; "
            "ours / the paper's):\n\n" + paper_layout(task, rows) + "\n"
        )
    points = []
    for row in rows:
        done = [r for r in row.runs if r.finished]
        if done:
            evals = [r for r in done if r.eval_ret is not None]
            eval_pt = None
            if evals:
                eval_pt = (
                    float(np.mean([r.eval_ret for r in evals])),
                    float(np.mean([r.eval_cost[0] for r in evals])),
                )
            ret = float(np.mean([r.ret for r in done]))
            points.append((row.algo, ret, float(np.mean([r.cost[0] for r in done])), eval_pt))
    if not rows:  # nothing trained yet: no empty task directory, no empty panel
        return text, None
    args.summary_points[task] = points
    args.summary_rows[task] = rows
    task_dir.mkdir(parents=True, exist_ok=True)
    (task_dir / "results.md").write_text(text + f"\nCommand:\n\n    {command}\n")
    png = None
    if plot_dirs and not args.no_plot:
        png = task_dir / "curves.png"
        proc = subprocess.run(
            [tool("acpo-plot"), *plot_dirs, "--out", str(png)],
            capture_output=True,
            text=True,
            env={**os.environ, "MPLBACKEND": "Agg"},
        )
        if proc.returncode != 0:
            print(f"learning: acpo-plot failed for {task}:\n{proc.stderr}", file=sys.stderr)
            png = None
    return text, png


def discover_tasks(out: Path) -> list[str]:
    if not out.is_dir():
        return []
    return sorted(p.name for p in out.iterdir() if p.is_dir() and any(p.glob("*/seed*/")))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bench/learning.py",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--tasks", nargs="+", help="task ids (report-only: default all in --out)")
    parser.add_argument(
        "--algos",
        nargs="+",
        default=list(ALGORITHMS),
        choices=list(ALGORITHMS),
        metavar="ALGO",
        help=f"algorithms, of: {' '.join(ALGORITHMS)}",
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="training seeds")
    parser.add_argument("--steps", type=int, default=1_000_000, help="total env steps per run")
    parser.add_argument("--num-envs", type=int, default=8, help="vector envs per run")
    parser.add_argument(
        "--jobs", type=int, default=2, help=f"parallel runs (budget here: {PARALLEL_BUDGET})"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/learning"), help="<out>/<task>/<algo>/seed<k>/"
    )
    parser.add_argument("--last-epochs", type=int, default=5, help="table averaging window")
    parser.add_argument(
        "--eval-episodes", type=int, default=10, help="episodes per eval seed; 0: no evaluation"
    )
    parser.add_argument("--eval-seeds", type=int, default=10, help="evaluation seeds")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="algorithm-config override for every selected algorithm that has the field "
        f"(tuples comma-separated; also run fields {', '.join(RUN_OVERRIDES)}); repeatable",
    )
    parser.add_argument(
        "--results",
        type=Path,
        help="copy each finished run's record (metrics, run.json, final policy, evaluation) "
        "into RESULTS/<task>/<algo>/seed<k>/ (report from it with --out RESULTS --report-only)",
    )
    parser.add_argument("--report-only", action="store_true", help="no runs, rebuild the report")
    parser.add_argument(
        "--park",
        action="store_true",
        help="no runs: copy each unfinished run's newest checkpoint (with its metrics and "
        f"run.json) into RESULTS/<task>/<algo>/seed<k>/{PARK_DIR}/, from where the next "
        "invocation with --results continues it, on this machine or another (done on its "
        "own when a campaign with --results stops)",
    )
    parser.add_argument(
        "--include-partial", action="store_true", help="also aggregate unfinished runs"
    )
    parser.add_argument("--no-plot", action="store_true", help="skip acpo-plot")
    parser.add_argument(
        "--summary", action="store_true", help="print the RESULTS.md block (command, date, tables)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.algos = list(dict.fromkeys(args.algos))
    args.seeds = list(dict.fromkeys(args.seeds))
    if args.tasks is None:
        if not args.report_only:
            parser.error("--tasks is required (unless --report-only)")
        args.tasks = discover_tasks(args.out)
        if not args.tasks:
            parser.error(f"--report-only: no run dirs under {args.out}")
    if args.park and (args.results is None or args.report_only):
        parser.error("--park needs --results (and no --report-only)")
    if args.jobs < 1 or args.num_envs < 1 or args.steps < 1 or args.last_epochs < 1:
        parser.error("--jobs, --num-envs, --steps and --last-epochs must be >= 1")
    if args.jobs > PARALLEL_BUDGET:
        print(
            f"learning: warning: --jobs {args.jobs} exceeds the budget of {PARALLEL_BUDGET} "
            f"parallel runs ({os.cpu_count()} cores); runs will contend and steps/s is not "
            "comparable",
            file=sys.stderr,
        )
    try:
        per_algo, run_over = filter_overrides(parse_set(args.overrides), args.algos)
        configs = {a: algorithm_config(a, per_algo[a], args.steps) for a in args.algos}
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    for key in parse_set(args.overrides):
        takers = [a for a in args.algos if key in per_algo[a]]
        if key not in run_over and len(takers) < len(args.algos):
            print(f"learning: --set {key} applies to {', '.join(takers)} only")
    for algo, cfg in configs.items():
        if cfg.steps_per_epoch % args.num_envs and not args.report_only:
            parser.error(
                f"{algo}: steps_per_epoch={cfg.steps_per_epoch} is not a multiple of "
                f"--num-envs {args.num_envs}"
            )
        if final_epoch(args.steps, cfg.steps_per_epoch) < args.last_epochs:
            print(
                f"learning: warning: {algo} has fewer epochs than --last-epochs {args.last_epochs}"
            )
    plans = make_plans(args, per_algo, run_over)
    args.summary_points = {}
    args.summary_rows = {}
    command = "python bench/learning.py " + shlex.join(argv)
    date = datetime.date.today().isoformat()

    failed: list[Job] = []
    if args.park:
        parked = [p for p in plans if park_run(p, args) is not None]
        print(f"learning: {len(parked)} unfinished run(s) parked in {args.results}")
        return 0
    if not args.report_only:
        jobs: list[Job] = []
        by_dir = {p.run_dir: p for p in plans}
        option_defaults = {
            a: config_lib.to_dict(get_algorithm(a).config_class()) for a in args.algos
        }
        for plan in plans:
            restore_run(plan, args)
            expected = config_lib.to_dict(configs[plan.algo])
            state = run_state(plan.run_dir, plan.target_epoch)
            defaults = option_defaults[plan.algo]
            diff = config_mismatch(plan.run_dir, expected, defaults) if state != "fresh" else []
            if diff:
                print(
                    f"learning: warning: {plan.run_dir} was trained with other {', '.join(diff)} "
                    "(delete it for a clean run)",
                    file=sys.stderr,
                )
            if state == "done":
                job = eval_job(plan, args)
                if job is not None:
                    jobs.append(job)
            else:
                jobs.append(train_job(plan, args, resume=state == "resume"))
        skipped = sum(run_state(p.run_dir, p.target_epoch) == "done" for p in plans)
        print(
            f"learning: {len(plans)} runs, {skipped} already done, "
            f"{sum(j.kind == 'train' for j in jobs)} to train, up to {args.jobs} at a time",
            flush=True,
        )

        def followups(job: Job, rc: int) -> list[Job]:
            if rc != 0:
                return []
            plan = by_dir[job.run_dir]
            if job.kind == "eval":
                export_record(plan, args)
                return []
            if run_state(plan.run_dir, plan.target_epoch) != "done":
                print(f"learning: {job.label} exited before its final epoch", file=sys.stderr)
                return []
            nxt = eval_job(plan, args)
            if nxt is None:
                export_record(plan, args)
            return [nxt] if nxt is not None else []

        for plan in plans:  # records of runs finished earlier (idempotent)
            if eval_job(plan, args) is None:
                export_record(plan, args)

        previous = signal.getsignal(signal.SIGTERM)

        def on_term(signum, frame):
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, on_term)
        try:
            failed = run_jobs(jobs, args.jobs, followups)
        except KeyboardInterrupt:
            print("learning: interrupted; rerun the same command to resume", file=sys.stderr)
            return 130
        finally:
            signal.signal(signal.SIGTERM, previous)
            for plan in plans:  # an unfinished run survives the machine (with --results)
                park_run(plan, args)

    blocks = []
    for task in args.tasks:
        text, png = report_task(task, plans, args, command, date)
        print("\n" + text)
        if task in args.summary_rows:
            wrote = f"learning: wrote {args.out / task / 'results.md'}"
            print(wrote + (f" and {png}" if png else ""))
        blocks.append(text + (f"\nCurves: `{png}`.\n" if png else ""))
    summary = (
        f"## Learning: {', '.join(args.tasks)}, {args.steps:,} steps, {len(args.algos)} "
        f"algorithms x {len(args.seeds)} seeds — {date}\n\n"
        f"Command ({args.jobs} runs at a time, {os.cpu_count()} cores, N = {args.num_envs}):\n\n"
        f"    {command}\n\n"
    )
    if args.eval_episodes > 0 and args.summary_rows:
        limit = float(configs[args.algos[0]].cost_limit[0])
        summary += (
            "### All tasks, deterministic evaluation against the paper's Table 1\n\n"
            + combined_table(args.summary_rows, limit, len(args.tasks) * len(args.algos))
            + "\n\n"
        )
    summary += "\n".join(blocks)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.md").write_text(summary)
    if args.summary_points and not args.no_plot:
        limit = float(configs[args.algos[0]].cost_limit[0])
        if summary_figure(args.summary_points, limit, args.out / "summary.png"):
            print(f"learning: wrote {args.out / 'summary.png'}")
    if args.summary:
        print("\n" + summary)
    if failed:
        print(f"learning: {len(failed)} job(s) failed (see their logs)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
