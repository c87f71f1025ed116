"""Soak the three-process graph: random faults every ~minute, then compare with the offline run.

Not part of the test run (no ``test_`` prefix); run it by hand::

    .venv/bin/python tests/ros/soak.py --minutes 10 --workdir /tmp/soak

Every ``--period`` seconds (jittered) one node is killed (-9) and restarted (the learner with
``resume``) or paused for 1-5 s. At the end the run must equal the offline runner's (metrics
and final tensors), and the RSS of each process is printed at its first and last sample.
"""

from __future__ import annotations

import argparse
import random
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from graph_processes import Graph
from test_graph import assert_same_run

from acpo_learner.algos import ACPOConfig
from acpo_learner.runner import RunConfig, train

TASK = "SafetyHalfCheetahVelocity-v1"


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--period", type=float, default=60.0, help="seconds between faults")
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="of the fault schedule")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    shared = {"task": TASK, "num_envs": 2, "seed": 11, "steps_per_epoch": 2000}
    # About 1.5 s of rollout and update per epoch here: enough epochs for the whole soak.
    epochs = max(4, int(args.minutes * 60 / 1.5))
    algo = {"total_steps": epochs * 2000, "update_iters": 2, "batch_size": 500}
    offline_dir = args.workdir / "offline"
    print(f"offline reference: {epochs} epochs", flush=True)
    run = RunConfig(task=TASK, num_envs=2, seed=11, run_dir=str(offline_dir), progress=False,
                    tensorboard=False)  # fmt: skip
    offline = train(run, ACPOConfig(steps_per_epoch=2000, **algo))
    params = {
        "sim": {**shared, "chunk_steps": 100},
        "executor": {"steps_per_epoch": 2000},
        "learner": {**shared, **algo, "run_dir": args.workdir / "run", "tensorboard": "false"},
    }
    rss: dict[str, list[int]] = {}
    with Graph(args.workdir, rng.randint(101, 200), params) as graph:
        graph.start_all()
        deadline = time.monotonic() + args.minutes * 60
        next_fault = time.monotonic() + args.period * rng.uniform(0.5, 1.5)
        while graph.procs["learner"].poll() is None and time.monotonic() < deadline:
            for name, proc in graph.procs.items():
                if proc.poll() is None:
                    rss.setdefault(f"{name}#{len(graph.starts[name])}", []).append(
                        rss_kib(proc.pid)
                    )
            if time.monotonic() >= next_fault:
                node, kind = rng.choice(list(params)), rng.choice(["kill", "pause"])
                print(f"{time.strftime('%X')} epoch {graph.epochs()}: {kind} {node}", flush=True)
                if kind == "kill":
                    graph.kill(node)
                    graph.start(node, **({"resume": "true"} if node == "learner" else {}))
                else:
                    graph.pause(node, rng.uniform(1.0, 5.0))
                next_fault = time.monotonic() + args.period * rng.uniform(0.5, 1.5)
            time.sleep(1.0)
        if graph.procs["learner"].poll() is None:  # time is up: let it finish the run
            print("soak time over; waiting for the run to finish", flush=True)
        code = graph.finish(timeout=args.minutes * 60 + 600)
        graph.signal("sim", signal.SIGINT)
        assert code == 0, graph.tails()
        assert_same_run(offline, graph.metrics(), offline_dir, graph.run_dir)
    print(f"identical to the offline run: {epochs} epochs")
    for name, samples in rss.items():
        if len(samples) > 5:
            print(f"RSS {name}: {samples[2] / 1024:.0f} MiB -> {samples[-1] / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
