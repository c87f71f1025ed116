"""Throughput cost of recording (or of sim/image frames): the composed stack with it off and on.

The same task, N and algorithm config, trained through ``run_stack`` (acpo-stack's graph in
this process) with recording off and on, alternating (off, on, off, on, ... for
``--repetitions``), each run in a fresh run directory and rclpy context. Reported per mode:
training steps/s and rollout steps/s (mean over the epochs after the first, which carries
start-up, then over the repetitions), the process's CPU time per env step (all threads: what
recording adds on a core of its own, less sensitive than rates to other jobs on the core), the
ratios on/off, and the bag's size and message count. A first, unmeasured one-epoch run
compiles the update.

Recording adds work to the rollout's exchange only (one raw take and one write per message),
so the update dilutes its cost in the training rate; the rollout ratio bounds it.

``--what image`` measures the sim's rendered frames instead (``--image-period``, default 1 s,
320x240): each frame is drawn in the sim's timer, holding the lock-step while it draws.

Usage (pin it to a free core)::

    taskset -c 0 python bench/record_overhead.py --num-envs 8 --epochs 3 --steps-per-epoch 20000
    taskset -c 0 python bench/record_overhead.py --what image --image-period 1 --epochs 3
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(int(time.time()) % 90 + 5))

import rclpy
from rclpy.context import Context

from acpo_learner.algos import get_algorithm
from acpo_learner.nodes.stack import run_stack
from acpo_learner.runner import RunConfig


def one_run(args, cfg, on: bool) -> dict[str, float]:
    run_dir = Path(tempfile.mkdtemp(prefix=f"{args.what}-bench-{'on' if on else 'off'}-"))
    record = on and args.what == "record"
    images = {"image_period": args.image_period} if on and args.what == "image" else None
    run = RunConfig(
        task=args.task,
        algorithm=args.algorithm,
        num_envs=args.num_envs,
        seed=args.seed,
        run_dir=str(run_dir),
        progress=False,
        tensorboard=False,
    )
    bag = run_dir / "bag" if record else None
    counts: dict[str, int] = {}
    ctx = Context()
    rclpy.init(context=ctx)
    start, cpu = time.perf_counter(), time.process_time()
    try:
        records = run_stack(
            run, cfg, "/record_bench", ctx, 7200, record=bag, recorded=counts, sim_options=images
        )
    finally:
        rclpy.shutdown(context=ctx)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    timed = records[1:] if len(records) > 1 else records
    result = {
        "epoch_fps": [float(r["time/fps"]) for r in timed],
        "fps": float(np.mean([r["time/fps"] for r in timed])),
        "rollout_fps": float(np.mean([r["time/rollout_fps"] for r in timed])),
        "wall_s": wall,
        "cpu_us_per_step": 1e6 * cpu / cfg.total_steps,
        "messages": float(sum(counts.values())),
        "bag_mb": sum(p.stat().st_size for p in bag.iterdir()) / 1e6 if bag else 0.0,
    }
    shutil.rmtree(run_dir, ignore_errors=True)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="SafetyHalfCheetahVelocity-v1")
    parser.add_argument("--algorithm", "--algo", dest="algorithm", default="acpo")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--steps-per-epoch", type=int, default=20_000)
    parser.add_argument("--repetitions", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--what", choices=("record", "image"), default="record")
    parser.add_argument("--image-period", type=float, default=1.0)
    parser.add_argument(
        "--warmup",
        type=lambda v: v.lower() in ("1", "true", "yes"),
        default=True,
        help="first train one epoch, unmeasured (default true)",
    )
    args = parser.parse_args()
    cls = get_algorithm(args.algorithm)
    cfg = cls.config_class(
        steps_per_epoch=args.steps_per_epoch, total_steps=args.epochs * args.steps_per_epoch
    )
    print(
        f"task {args.task}, {args.algorithm} (default config, steps_per_epoch "
        f"{cfg.steps_per_epoch}), N={args.num_envs}, {args.epochs} epochs per run, "
        f"{args.repetitions} repetitions, {args.what} alternating off/on"
        + (f" (image every {args.image_period} s)" if args.what == "image" else ""),
        flush=True,
    )
    if args.warmup:  # compiles the update (torch.compile) once, outside the measurements
        one_run(
            args,
            cls.config_class(steps_per_epoch=cfg.steps_per_epoch, total_steps=cfg.steps_per_epoch),
            on=False,
        )
    runs: dict[str, list[dict[str, float]]] = {"off": [], "on": []}
    for rep in range(args.repetitions):
        for mode in ("off", "on"):
            result = one_run(args, cfg, on=mode == "on")
            runs[mode].append(result)
            print(
                f"rep {rep + 1} {args.what} {mode:>3}: {result['fps']:.1f} training steps/s "
                f"(epochs {', '.join(f'{v:.1f}' for v in result['epoch_fps'])}), "
                f"{result['rollout_fps']:.0f} rollout steps/s, wall {result['wall_s']:.1f} s, "
                f"CPU {result['cpu_us_per_step']:.0f} us/step"
                + (
                    f", {result['messages']:.0f} messages, {result['bag_mb']:.1f} MB"
                    if mode == "on" and args.what == "record"
                    else ""
                ),
                flush=True,
            )
    mean = {
        mode: {k: float(np.mean([r[k] for r in rs])) for k in rs[0] if k != "epoch_fps"}
        for mode, rs in runs.items()
    }
    print(
        f"| {args.what} | training steps/s (each run) | mean | rollout steps/s (mean) "
        "| process CPU us/step (each run) |"
    )
    print("|---|---|---|---|---|")
    for mode, rs in runs.items():
        each = ", ".join(f"{r['fps']:.1f}" for r in rs)
        cpu = ", ".join(f"{r['cpu_us_per_step']:.0f}" for r in rs)
        print(
            f"| {mode} | {each} | {mean[mode]['fps']:.1f} | {mean[mode]['rollout_fps']:.0f} "
            f"| {cpu} |"
        )
    ratio = mean["on"]["fps"] / mean["off"]["fps"]
    rollout_ratio = mean["on"]["rollout_fps"] / mean["off"]["rollout_fps"]
    print(
        f"ratio on/off: training {ratio:.3f} (cost {100 * (1 - ratio):.1f} %), "
        f"rollout {rollout_ratio:.3f} (cost {100 * (1 - rollout_ratio):.1f} %)"
    )
    # CPU time per step is what recording adds on a core of its own; wall-clock rates also
    # move with whatever else shares the core.
    cpu_ratio = mean["on"]["cpu_us_per_step"] / mean["off"]["cpu_us_per_step"]
    print(f"process CPU per step on/off: {cpu_ratio:.3f} (cost {100 * (cpu_ratio - 1):.1f} %)")


if __name__ == "__main__":
    main()
