"""Training throughput of the ROS 2 graph against the offline runner, as ratios from one run.

Three ways to train the same task, N and algorithm config, each for ``--epochs`` epochs:

* ``offline``: ``acpo_learner.runner.train`` (a plain Python loop, no ROS);
* ``composed``: ``acpo-stack``'s graph in this process (``run_stack``: sim node, policy executor
  and learner node on one executor, real DDS topics);
* ``3-process``: the ``sim_node``, ``policy_executor`` and ``learner_node`` console scripts as
  three processes (in one private network namespace when run as root).

``--executors lean rclpy`` runs the two graph modes once per executor (``ACPO_EXECUTOR``:
:class:`acpo_msgs_py.executor.LeanExecutor`, the default, and rclpy's
``SingleThreadedExecutor``), alternating, so their ratio comes from one run; ``--reps R``
repeats the whole sequence R times (each ratio against the same repetition's offline run);
``--inspection on off`` runs the graph modes with and without the sim's per-step
``sim/reward`` and ``sim/cost`` topics; ``--in-process on off`` runs the composed graph with
its lock-step pair linked in-process (the default) and through DDS (``ACPO_IN_PROCESS``);
``--fastdds-profile on off`` runs the three-process graph with and without the stack's Fast DDS
profile (``acpo_msgs_py/middleware.py``; the composed graph runs in this process, whose
profile is chosen once, at start: on unless ``ACPO_FASTDDS_PROFILE=0``).

Reported per mode: training steps/s (env steps of an epoch / wall time of the epoch, rollout
and update together, mean over the epochs after the first, which carries start-up), rollout
steps/s, an epoch's seconds split into its rollout, the algorithm's update and the rest (in
the graph: the epoch's hand-over to the learner), and the ratio to the offline runner. Usage::

    python bench/ros_throughput.py --task SafetyHalfCheetahVelocity-v1 --num-envs 8 --epochs 3
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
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
from acpo_learner.runner import RunConfig, train
from acpo_msgs_py.middleware import PROFILE, PROFILE_VARIABLES, SWITCH, use_stack_profile

BIN = Path(sys.executable).parent


def summarize(records: list[dict]) -> dict[str, float]:
    timed = records[1:] if len(records) > 1 else records
    return {
        "fps": float(np.mean([r["time/fps"] for r in timed])),
        "rollout_fps": float(np.mean([r["time/rollout_fps"] for r in timed])),
        "epoch_s": float(np.mean([r["time/epoch"] for r in timed])),
        "rollout_s": float(np.mean([r["time/rollout"] for r in timed])),
        "update_s": float(np.mean([r["time/update"] for r in timed])),
    }


def offline(run: RunConfig, cfg) -> list[dict]:
    return train(run, cfg)


#: Sim node options of the graph modes (``--inspection off``: no per-step sim/reward, sim/cost).
SIM_OPTIONS: dict[str, bool] = {}
#: Whether the three processes use the stack's Fast DDS profile (``--fastdds-profile``).
CHILD_PROFILE = {"on": True}


def composed(run: RunConfig, cfg) -> list[dict]:
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        return run_stack(run, cfg, "/bench", ctx, timeout_sec=3600, sim_options=SIM_OPTIONS)
    finally:
        rclpy.shutdown(context=ctx)


def three_processes(run: RunConfig, cfg) -> list[dict]:
    shared = {
        "task": run.task,
        "num_envs": run.num_envs,
        "seed": run.seed,
        "steps_per_epoch": cfg.steps_per_epoch,
    }

    sim_options = {k: str(v).lower() for k, v in SIM_OPTIONS.items()}

    def args(**params) -> str:
        return "--ros-args -r __ns:=/bench3 " + " ".join(f"-p {k}:={v}" for k, v in params.items())

    learner = args(**shared, total_steps=cfg.total_steps, run_dir=run.run_dir, tensorboard="false")
    netns = os.geteuid() == 0 and shutil.which("unshare") and shutil.which("ip")
    script = f"""
        {"ip link set lo up" if netns else ":"}
        {shlex.quote(str(BIN / "sim_node"))} {args(**shared, **sim_options)} > sim.log 2>&1 & S=$!
        {shlex.quote(str(BIN / "policy_executor"))} {args(steps_per_epoch=cfg.steps_per_epoch)} \
            > executor.log 2>&1 & E=$!
        {shlex.quote(str(BIN / "learner_node"))} {learner} > learner.log 2>&1
        kill -INT $S $E; wait $S $E
    """
    wrapper = ["unshare", "-n"] if netns else []
    env = dict(os.environ)
    if env.get(PROFILE_VARIABLES[0]) == str(PROFILE):  # this process's choice: each child decides
        del env[PROFILE_VARIABLES[0]]
    env[SWITCH] = "1" if CHILD_PROFILE["on"] else "0"
    subprocess.run([*wrapper, "bash", "-c", script], cwd=run.run_dir, check=True, env=env)
    lines = (Path(run.run_dir) / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


MODES = {"offline": offline, "composed": composed, "3-process": three_processes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="SafetyHalfCheetahVelocity-v1")
    parser.add_argument("--algorithm", "--algo", dest="algorithm", default="acpo")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--steps-per-epoch", type=int, default=20_000)
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    parser.add_argument("--reps", type=int, default=1, help="repetitions of the whole sequence")
    parser.add_argument(
        "--inspection", nargs="+", default=["on"], choices=["on", "off"],
        help="the sim's per-step sim/reward and sim/cost topics in the graph modes",
    )  # fmt: skip
    parser.add_argument(
        "--in-process", nargs="+", default=["on"], choices=["on", "off"],
        help="the composed graph's lock-step pair linked in-process (ACPO_IN_PROCESS)",
    )  # fmt: skip
    parser.add_argument(
        "--fastdds-profile", nargs="+", default=["on"], choices=["on", "off"],
        help="the stack's Fast DDS profile in the three-process graph (ACPO_FASTDDS_PROFILE)",
    )  # fmt: skip
    parser.add_argument(
        "--executors", nargs="+", default=["lean"], choices=["lean", "rclpy"],
        help="ACPO_EXECUTOR values to run the graph modes with",
    )  # fmt: skip
    args = parser.parse_args()
    profile_status = use_stack_profile()  # before this process's first participant
    cls = get_algorithm(args.algorithm)
    cfg = cls.config_class(
        steps_per_epoch=args.steps_per_epoch, total_steps=args.epochs * args.steps_per_epoch
    )
    print(
        f"task {args.task}, {args.algorithm} (default config, steps_per_epoch "
        f"{cfg.steps_per_epoch}), N={args.num_envs}, {args.epochs} epochs per mode; "
        f"Fast DDS profile of this process (offline, composed): {profile_status}"
    )
    results: dict[str, list[dict[str, float]]] = {}
    one_rep = [(mode, None, None, None, None) for mode in args.modes if mode == "offline"]
    one_rep += [
        (m, e, i, p, f)
        for e in args.executors
        for i in args.inspection
        for m in args.modes
        if m != "offline"
        for p in (args.in_process if m == "composed" else ["on"])
        for f in (args.fastdds_profile if m == "3-process" else ["on"])
    ]
    for mode, executor, inspection, linked, profile in one_rep * args.reps:  # reps alternate
        label = mode
        if executor is not None:
            os.environ["ACPO_EXECUTOR"] = executor
            os.environ["ACPO_IN_PROCESS"] = "1" if linked == "on" else "0"
            SIM_OPTIONS["inspection"] = inspection == "on"
            tags = [executor] if len(args.executors) > 1 else []
            tags += [f"inspection {inspection}"] if len(args.inspection) > 1 else []
            if mode == "composed" and len(args.in_process) > 1:
                tags.append(f"in-process {linked}")
            CHILD_PROFILE["on"] = profile == "on"
            if mode == "3-process" and len(args.fastdds_profile) > 1:
                tags.append(f"Fast DDS profile {profile}")
            label = f"{mode} ({', '.join(tags)})" if tags else mode
        run_dir = tempfile.mkdtemp(prefix=f"ros-bench-{mode}-")
        run = RunConfig(
            task=args.task,
            algorithm=args.algorithm,
            num_envs=args.num_envs,
            run_dir=run_dir,
            progress=False,
            tensorboard=False,
        )
        start = time.perf_counter()
        records = MODES[mode](run, cfg)
        result = summarize(records)
        result["wall_s"] = time.perf_counter() - start
        results.setdefault(label, []).append(result)
        shutil.rmtree(run_dir, ignore_errors=True)
    # Ratios per repetition (each against the offline run of the same repetition).
    base = results.get("offline")
    print("| mode | training steps/s (each rep) | rollout steps/s "
          "| s per epoch: rollout + update + rest "
          "| ratio to offline (each rep) | mean ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for mode, reps in results.items():
        fps = ", ".join(f"{r['fps']:.0f}" for r in reps)
        rollout = ", ".join(f"{r['rollout_fps']:.0f}" for r in reps)
        parts = ", ".join(
            f"{r['rollout_s']:.2f} + {r['update_s']:.2f} + "
            f"{r['epoch_s'] - r['rollout_s'] - r['update_s']:.2f}"
            for r in reps
        )
        if base:
            ratios = [r["fps"] / b["fps"] for r, b in zip(reps, base, strict=True)]
            each, mean = ", ".join(f"{x:.2f}" for x in ratios), f"{np.mean(ratios):.2f}"
        else:
            each = mean = "-"
        print(f"| {mode} | {fps} | {rollout} | {parts} | {each} | {mean} |")


if __name__ == "__main__":
    main()
