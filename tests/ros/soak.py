"""Soak the three-process graph: random faults every ~minute, then compare with the offline run.

Not part of the test run (no ``test_`` prefix); run it by hand::

    .venv/bin/python tests/ros/soak.py --minutes 10 --workdir /tmp/soak
    .venv/bin/python tests/ros/soak.py --sims 4 --epochs 300 --workdir /tmp/soak4

A several-sim reference can train beside the soak, on the other core: ``--reference-only``
trains it into its ``--workdir`` and stops; ``--reference-from THAT_WORKDIR`` soaks at once
and, at the end, waits for that reference and compares with it::

    taskset -c 1 python tests/ros/soak.py --sims 4 --epochs 900 --reference-only --workdir /tmp/r
    taskset -c 0 python tests/ros/soak.py --sims 4 --epochs 900 --minutes 60 \
        --reference-from /tmp/r --workdir /tmp/s

Every ``--period`` seconds (jittered) one process is killed (-9) and restarted (the learner
with ``resume``) or paused for 1-5 s. With one sim the run must equal the offline runner's
(metrics and final tensors); with ``--sims K`` (K sim + executor pairs in ``/sim_i`` feeding
one learner, 2 envs each) it must equal the same graph's fault-free run, trained first (each
executor samples on its own stream, so no offline run reproduces it). Each process's RSS is
printed after its warm-up (a tenth of its samples) and at its last sample.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from graph_processes import Graph
from test_graph import assert_same_run, without_ros_counters

from acpo_learner.algos import ACPOConfig
from acpo_learner.runner import RunConfig, train

TASK = "SafetyHalfCheetahVelocity-v1"


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def train_reference(args, epochs, steps, algo, graph_for) -> tuple[list[dict], Path]:
    """The run the soak must equal: the offline runner's (one sim) or the same graph's
    without faults (several sims)."""
    sims = args.sims
    reference_dir = args.workdir / ("offline" if sims == 1 else "reference")
    print(f"reference ({'offline runner' if sims == 1 else 'fault-free graph'}): "
          f"{epochs} epochs, {sims} sim(s)", flush=True)  # fmt: skip
    if sims == 1:
        run = RunConfig(task=TASK, num_envs=2, seed=11, run_dir=str(reference_dir),
                        progress=False, tensorboard=False)  # fmt: skip
        return train(run, ACPOConfig(steps_per_epoch=steps, **algo)), reference_dir
    reference_dir.mkdir(parents=True, exist_ok=True)
    with graph_for(reference_dir) as graph:
        graph.start_all()
        assert graph.finish(timeout=epochs * 60 + 600) == 0, graph.tails()
        # The ros/* counters (re-sends, restarts) are the faults' own: not compared.
        reference = [without_ros_counters(r) for r in graph.metrics()]
    print(f"reference done: {len(reference)} epochs", flush=True)
    return reference, graph.run_dir


def wait_for_reference(workdir: Path, epochs: int) -> tuple[list[dict], Path]:
    """The records of a ``--reference-only`` run of ``epochs`` epochs (waits for it)."""
    done = workdir / "reference.done"
    print(f"waiting for the reference in {workdir}", flush=True)
    deadline = time.monotonic() + epochs * 60 + 600
    while not done.exists():
        assert time.monotonic() < deadline, f"no {done} after {epochs * 60 + 600} s"
        time.sleep(5.0)
    assert int(done.read_text()) == epochs, f"{done}: another epoch count"
    run_dir = workdir / "reference" / "run"
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [without_ros_counters(json.loads(line)) for line in lines if line.strip()], run_dir


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--period", type=float, default=60.0, help="seconds between faults")
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="of the fault schedule")
    parser.add_argument("--sims", type=int, default=1, help="sim + executor pairs")
    parser.add_argument("--epochs", type=int, default=0, help="default: from --minutes")
    parser.add_argument("--reference-only", action="store_true", help="train the reference, stop")
    parser.add_argument("--reference-from", type=Path, help="a --reference-only workdir")
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    sims = args.sims
    # About 1.5 s of rollout and update per epoch here (one sim): enough for the whole soak.
    epochs = args.epochs or max(4, int(args.minutes * 60 / 1.5))
    steps = 2000 if sims == 1 else 500 * sims
    shared = {"task": TASK, "num_envs": 2 * sims, "seed": 11, "steps_per_epoch": steps}
    algo = {"total_steps": epochs * steps, "update_iters": 2, "batch_size": 500}
    domain = rng.randint(101, 200)
    if args.reference_only:
        domain = 201 + args.seed % 30  # never the soak's own (101-200)

    def graph_for(workdir: Path) -> Graph:
        learner = {**shared, **algo, "run_dir": workdir / "run", "tensorboard": "false"}
        if sims == 1:
            params = {
                "sim": {**shared, "chunk_steps": 100},
                "executor": {"steps_per_epoch": steps},
                "learner": learner,
            }
            return Graph(workdir, domain, params)
        params: dict = {"learner": {**learner, "num_sims": sims}}
        ros_args = {}
        remaps = ["-r", "sim/transitions:=/sim/transitions"]
        remaps += ["-r", "learner/policy:=/learner/policy"]
        for i in range(sims):
            per_sim = {"num_envs": 2, "steps_per_epoch": 500, "sim_id": i}
            params[f"sim_{i}"] = {**shared, **per_sim, "chunk_steps": 100}
            params[f"executor_{i}"] = {"steps_per_epoch": 500, "sim_id": i}
            for name in (f"sim_{i}", f"executor_{i}"):
                ros_args[name] = ["-r", f"__ns:=/sim_{i}", *remaps]
        return Graph(workdir, domain, params, ros_args)

    reference_dir = args.workdir / ("offline" if sims == 1 else "reference")
    if args.reference_from is not None:
        reference = None  # compared at the end, once that reference has finished
    else:
        reference, reference_dir = train_reference(args, epochs, steps, algo, graph_for)
        if args.reference_only:
            (args.workdir / "reference.done").write_text(f"{epochs}\n")
            return 0
    rss: dict[str, list[int]] = {}
    with graph_for(args.workdir) as graph:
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
                node, kind = rng.choice(list(graph.params)), rng.choice(["kill", "pause"])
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
        assert code == 0, graph.tails()
        if reference is None:
            reference, reference_dir = wait_for_reference(args.reference_from, epochs)
        assert_same_run(reference, graph.metrics(), reference_dir, graph.run_dir)
    print(f"identical to the {'offline' if sims == 1 else 'fault-free'} run: {epochs} epochs")
    for name, samples in rss.items():
        if len(samples) > 10:
            warm = samples[len(samples) // 10]
            print(f"RSS {name}: {warm / 1024:.0f} MiB after warm-up -> "
                  f"{samples[-1] / 1024:.0f} MiB at the end ({len(samples)} samples)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
