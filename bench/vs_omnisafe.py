"""Training throughput against OmniSafe 0.5.0, side by side in one run on one machine.

For every task and algorithm, OmniSafe's training and ours run alternately (the order flips
each repetition, so a drift of the machine's speed hits both), each in its own process pinned
to one core (``taskset``) with torch and BLAS at one thread. Printed per pair: both training
rates (env steps per second over the epochs after the first, so that neither library's set-up
nor our one-time compilation counts; with ``--epochs 1``, the whole training call's), their
ratio, the whole-run ratio, the policy passes each ran per epoch and each process's peak RSS.

* OmniSafe: ``bench/omnisafe_driver.py`` in a virtual environment that has OmniSafe 0.5.0 and
  Safety-Gymnasium 1.0.0 (``--omnisafe-python VENV/bin/python``), with OmniSafe's defaults
  (1 env, 20 000 steps per epoch, the algorithm's passes and minibatch).
* Ours: the offline runner with ``acpo-train``'s defaults (N = 8 envs, metrics, TensorBoard
  and a checkpoint every epoch, as a user's run writes them).

``--set KEY=VALUE`` changes our side's config (OmniSafe's stays at its defaults), e.g.
``--set focops_mask=omnisafe`` trains our FOCOPS with OmniSafe 0.5.0's broadcast loss, whose
KL early stop ends epochs after a few passes where the per-state loss runs all 40
(``docs/algorithms.md`` §6): the same algorithm on both sides.

OmniSafe names: ppo_lag = PPOLag, cpo = CPO, focops = FOCOPS, cppo_pid = CPPOPID, p3o = P3O.
OmniSafe has no ACPO; ``acpo`` is compared with OmniSafe's PPOLag, the same PPO loop.

Building an OmniSafe venv on Python 3.11: a plain ``pip install omnisafe==0.5.0`` fails
(Safety-Gymnasium 1.0.0 pins pygame 2.1.0, which has no cp311 wheel, and gymnasium-robotics
needs numpy < 1.24). Install ``torch==2.13.0``, then numpy 1.23.5, gymnasium 0.28.1,
gymnasium-robotics 1.2.2, mujoco 2.3.3, pandas 2.0.3 and OmniSafe's other requirements, then
``safety-gymnasium==1.0.0 omnisafe==0.5.0`` with ``--no-deps``; Safety-Gymnasium 1.0.0 also
needs its dataclass array defaults turned into ``default_factory`` to import on 3.11.

    python bench/vs_omnisafe.py --omnisafe-python ~/omnisafe-venv/bin/python \
        --tasks SafetyHalfCheetahVelocity-v1 SafetyPointGoal1-v0 \
        --algos ppo_lag cpo focops cppo_pid p3o acpo --reps 2
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OMNISAFE_NAME = {
    "ppo_lag": "PPOLag",
    "cpo": "CPO",
    "focops": "FOCOPS",
    "cppo_pid": "CPPOPID",
    "p3o": "P3O",
    "acpo": "PPOLag",
}
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _learning():
    """bench/learning.py, for its ``--set`` rules (imported only when ``--set`` is given)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    import learning

    return learning


def ours_overrides(items: list[str], algo: str) -> dict:
    """``--set KEY=VALUE`` items as typed config values for ``algo`` (bench/learning.py's
    rules: a key no selected algorithm has is an error; so are run settings)."""
    if not items:
        return {}
    learning = _learning()
    per_algo, run = learning.filter_overrides(learning.parse_set(items), [algo])
    if run:
        raise ValueError(f"--set {', '.join(run)}: run settings are not set in this bench")
    return per_algo[algo]


def items_for(items: list[str], algo: str) -> list[str]:
    """The ``--set`` items whose key ``algo``'s config has (what its child run is given)."""
    if not items:
        return []
    from acpo_learner.algos import get_algorithm

    learning = _learning()
    fields = learning.field_types(get_algorithm(algo).config_class)
    return [f"{k}={v}" for k, v in learning.parse_set(items).items() if k in fields]


def train_ours(
    algo: str,
    task: str,
    epochs: int,
    steps_per_epoch: int,
    kl_stop: bool,
    overrides: dict | None = None,
) -> dict:
    """``acpo-train``'s defaults (and ``overrides``) for ``epochs`` epochs in a scratch run
    dir; rates and passes."""
    from acpo_learner.algos import get_algorithm
    from acpo_learner.runner import RunConfig, train

    cls = get_algorithm(algo)
    with tempfile.TemporaryDirectory(prefix="acpo-bench-") as run_dir:
        run = RunConfig(task=task, algorithm=algo, run_dir=run_dir, progress=False)
        config = cls.config_class(
            **(overrides or {}),
            total_steps=epochs * steps_per_epoch,
            steps_per_epoch=steps_per_epoch,
            kl_early_stop=kl_stop and cls.config_class().kl_early_stop,
        )
        start = time.perf_counter()
        records = train(run, config)
        train_s = time.perf_counter() - start
    steps = epochs * steps_per_epoch
    return {
        "library": "ours",
        "algo": algo,
        "task": task,
        "epochs": epochs,
        "env_steps": steps,
        "train_s": train_s,
        "steps_per_s": steps / train_s,
        "epoch_s": [r["time/epoch"] for r in records],
        "rollout_s": [r["time/rollout"] for r in records if "time/rollout" in r],
        "update_s": [r["time/update"] for r in records],
        "passes": [r.get("policy/passes", float("nan")) for r in records],
        "ep_ret": [r["episode/return"] for r in records],
        "ep_cost": [r.get("episode/cost", float("nan")) for r in records],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def steady_rate(result: dict) -> float:
    """Steps/s over the epochs after the first (which includes OmniSafe's and our set-up in
    the training call, and our one-time compilation); the whole run's rate with one epoch."""
    epochs = result.get("epoch_s") or []
    if len(epochs) < 2:
        return result["steps_per_s"]
    per_epoch = result["env_steps"] / result["epochs"]
    return per_epoch * (len(epochs) - 1) / sum(epochs[1:])


def run_child(cmd: list[str], core: int, out: Path, timeout: float) -> dict:
    env = {**os.environ, **ONE_THREAD}
    full = ["taskset", "-c", str(core), *cmd, "--out", str(out)]
    proc = subprocess.run(full, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0 or not out.exists():
        tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-15:])
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed (exit {proc.returncode}):\n{tail}")
    return json.loads(out.read_text())


def omnisafe_cmd(args, algo: str, task: str) -> list[str]:
    cmd = [args.omnisafe_python, str(HERE / "omnisafe_driver.py"), OMNISAFE_NAME[algo], task]
    cmd += ["--epochs", str(args.epochs), "--steps-per-epoch", str(args.steps_per_epoch)]
    return cmd + (["--no-kl-stop"] if args.no_kl_stop else [])


def ours_cmd(args, algo: str, task: str) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", algo, task]
    cmd += ["--epochs", str(args.epochs), "--steps-per-epoch", str(args.steps_per_epoch)]
    for item in items_for(args.set, algo):
        cmd += ["--set", item]
    return cmd + (["--no-kl-stop"] if args.no_kl_stop else [])


def passes_text(values: list[float]) -> str:
    return "/".join(f"{v:.0f}" for v in values) or "-"


def report(rows: list[dict], reps: int) -> str:
    """Markdown: one row per (task, algorithm); both rates per repetition, ratios, passes."""
    lines = [
        "| task | algorithm | OmniSafe algorithm | OmniSafe steps/s | ours steps/s | ratio "
        "| median ratio | whole-run ratio | passes OmniSafe / ours "
        "| peak RSS MB OmniSafe / ours |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["task"], r["algo"]) for r in rows}, key=lambda k: (k[0], k[1]))
    for task, algo in keys:
        pair = [r for r in rows if r["task"] == task and r["algo"] == algo]
        omni = [p["omnisafe"] for p in pair]
        ours = [p["ours"] for p in pair]
        ratios = [steady_rate(u) / steady_rate(o) for o, u in zip(omni, ours, strict=True)]
        whole = [u["steps_per_s"] / o["steps_per_s"] for o, u in zip(omni, ours, strict=True)]
        omni_rates = ", ".join(f"{steady_rate(o):.0f}" for o in omni)
        our_rates = ", ".join(f"{steady_rate(u):.0f}" for u in ours)
        lines.append(
            f"| {task} | {algo} | {OMNISAFE_NAME[algo]} "
            f"| {omni_rates} | {our_rates} "
            f"| {', '.join(f'{x:.1f}×' for x in ratios)} | **{np.median(ratios):.1f}×** "
            f"| {', '.join(f'{x:.1f}×' for x in whole)} "
            f"| {passes_text(omni[0]['passes'])} / {passes_text(ours[0]['passes'])} "
            f"| {max(o['peak_rss_mb'] for o in omni):.0f} / "
            f"{max(u['peak_rss_mb'] for u in ours):.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--omnisafe-python", help="python of a venv with OmniSafe 0.5.0")
    parser.add_argument("--tasks", nargs="+", default=["SafetyHalfCheetahVelocity-v1"])
    parser.add_argument("--algos", nargs="+", default=list(OMNISAFE_NAME))
    parser.add_argument("--epochs", type=int, default=2, help="epochs per timed run")
    parser.add_argument("--steps-per-epoch", type=int, default=20_000)
    parser.add_argument("--reps", type=int, default=2, help="alternating repetitions")
    parser.add_argument("--core", type=int, default=0, help="CPU core every run is pinned to")
    parser.add_argument("--no-kl-stop", action="store_true", help="every pass, both libraries")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config value of our side, for the algorithms that have it (repeatable), e.g. "
        "focops_mask=omnisafe: OmniSafe 0.5.0's FOCOPS loss",
    )
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    parser.add_argument("--json", help="append every run's result to this JSON-lines file")
    parser.add_argument("--child", nargs=2, metavar=("ALGO", "TASK"), help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        algo, task = args.child
        overrides = ours_overrides(args.set, algo)
        result = train_ours(
            algo, task, args.epochs, args.steps_per_epoch, not args.no_kl_stop, overrides
        )
        Path(args.out).write_text(json.dumps(result))
        return 0
    if not args.omnisafe_python:
        parser.error("--omnisafe-python is required")
    unknown = [a for a in args.algos if a not in OMNISAFE_NAME]
    if unknown:
        parser.error(f"no OmniSafe counterpart for {unknown}; choose from {list(OMNISAFE_NAME)}")
    if args.set:
        learning = _learning()
        try:  # bench/learning.py's rules over the selected algorithms, before the first run
            learning.filter_overrides(learning.parse_set(args.set), args.algos)
        except ValueError as error:
            parser.error(str(error))
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    print(
        f"vs_omnisafe: {started}, {os.cpu_count()} cores, "
        f"core {args.core}, {args.epochs} epoch(s) of {args.steps_per_epoch} steps, "
        f"{args.reps} repetition(s)" + (f", ours with {' '.join(args.set)}" if args.set else ""),
        flush=True,
    )
    rows: list[dict] = []
    omnisafe_runs: dict[tuple[str, str, int], dict] = {}
    with tempfile.TemporaryDirectory(prefix="vs-omnisafe-") as tmp:
        for rep in range(args.reps):
            for task in args.tasks:
                for algo in args.algos:
                    pair: dict = {"task": task, "algo": algo, "rep": rep}
                    order = ("omnisafe", "ours") if rep % 2 == 0 else ("ours", "omnisafe")
                    key = (task, OMNISAFE_NAME[algo], rep)
                    for side in order:
                        if side == "omnisafe" and key in omnisafe_runs:
                            pair[side] = omnisafe_runs[key]  # acpo: PPOLag's run of this rep
                            continue
                        cmd = omnisafe_cmd(args, algo, task) if side == "omnisafe" else None
                        cmd = cmd or ours_cmd(args, algo, task)
                        out = Path(tmp) / f"{side}-{task}-{algo}-{rep}.json"
                        pair[side] = run_child(cmd, args.core, out, args.timeout)
                    omnisafe_runs[key] = pair["omnisafe"]
                    omni, ours = steady_rate(pair["omnisafe"]), steady_rate(pair["ours"])
                    print(
                        f"rep {rep} {task} {algo}: OmniSafe {OMNISAFE_NAME[algo]} "
                        f"{omni:.0f} steps/s (passes {passes_text(pair['omnisafe']['passes'])}), "
                        f"ours {ours:.0f} steps/s (passes {passes_text(pair['ours']['passes'])}): "
                        f"{ours / omni:.1f}x",
                        flush=True,
                    )
                    rows.append(pair)
                    if args.json:
                        with open(args.json, "a") as f:
                            f.write(json.dumps(pair) + "\n")
    print()
    print(report(rows, args.reps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
