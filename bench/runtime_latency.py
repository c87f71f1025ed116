"""Latency and memory of the robot-side runtime (acpo_runtime) against the training stack's.

For a HalfCheetah-sized (17 -> 64-64 -> 6) and a Humanoid-sized (376 -> 64-64 -> 17) policy
with random weights it prints, each measured in a fresh interpreter:

1. µs per action (p50, p99, mean over ``--calls`` single observations):
   ``RuntimePolicy.act`` (normalize, MLP mean, scale and clip), the deployment node's
   per-observation path without ROS (``DeployCore.offer`` + ``tick``: validation, staleness
   check, act), and, for comparison, the training stack's ``Policy.act(obs,
   deterministic=True)`` + ``scale_action`` (torch process, numpy acting path);
2. the resident set size (VmRSS, and its peak VmHWM) of a process that imports the runtime and
   its node module (numpy, safetensors, rclpy) and loads the policy; of one that imports torch
   and acpo_learner and loads the same policy; and of one that imports today's deployment path,
   ``acpo_learner.nodes.policy_executor`` (torch, MuJoCo, safe_sim_bridge, rclpy);
3. the on-disk size of the packages each imports that the other does not.

    python bench/runtime_latency.py --calls 20000

Timings are of whatever else the machine runs at the same time: compare the rows of one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SIZES = {"HalfCheetah": (17, 6), "Humanoid": (376, 17)}
HIDDEN = (64, 64)


def write_policy(path: Path, obs_dim: int, act_dim: int, seed: int = 0) -> None:
    """A policy file of random weights (numpy only), in acpo-export's format."""
    from safetensors.numpy import save_file

    rng = np.random.default_rng(seed)
    sizes = (obs_dim, *HIDDEN, act_dim)
    tensors = {}
    for i in range(len(sizes) - 1):
        bound = 1.0 / np.sqrt(sizes[i])
        tensors[f"actor.mean_net.weights.{i}"] = rng.uniform(-bound, bound, sizes[i : i + 2])
        tensors[f"actor.mean_net.biases.{i}"] = rng.uniform(-bound, bound, sizes[i + 1])
    tensors["actor.log_std"] = np.zeros(act_dim)
    tensors["obs_mean"] = rng.normal(0, 1, obs_dim)
    tensors["obs_inv_std"] = rng.uniform(0.5, 2.0, obs_dim)
    tensors = {k: np.ascontiguousarray(v, np.float32) for k, v in tensors.items()}
    bounds = ",".join(["-0.4"] * act_dim), ",".join(["0.4"] * act_dim)
    metadata = {
        "format": "acpo-policy/1",
        "obs_dim": str(obs_dim),
        "act_dim": str(act_dim),
        "hidden": ",".join(map(str, HIDDEN)),
        "obs_clip": "10.0",
        "seed": "0",
        "action_low": bounds[0],
        "action_high": bounds[1],
        "task": "bench",
        "algorithm": "random",
    }
    save_file(tensors, str(path), metadata=metadata)


def memory() -> dict[str, float]:
    """VmRSS and VmHWM of this process, MiB."""
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def percentiles(samples_ns: np.ndarray) -> dict[str, float]:
    us = samples_ns / 1e3
    return {
        "p50": float(np.percentile(us, 50)),
        "p99": float(np.percentile(us, 99)),
        "mean": float(us.mean()),
    }


def time_calls(fn, inputs: np.ndarray) -> dict[str, float]:
    for x in inputs[:200]:  # warm-up
        fn(x)
    samples = np.empty(len(inputs), np.int64)
    clock = time.perf_counter_ns
    for i, x in enumerate(inputs):
        start = clock()
        fn(x)
        samples[i] = clock() - start
    return percentiles(samples)


def observations(obs_dim: int, calls: int) -> np.ndarray:
    return np.random.default_rng(1).normal(0, 1, (calls, obs_dim)).astype(np.float32)


# ------------------------------------------------------------------ one mode per process
def mode_runtime(policy_file: str, calls: int) -> dict:
    import acpo_runtime.deploy_node  # noqa: F401  (the node's imports count: rclpy)
    from acpo_runtime.guard import DeployCore
    from acpo_runtime.policy import RuntimePolicy

    policy = RuntimePolicy.load(policy_file)
    mem = memory()
    heavy = [m for m in ("torch", "mujoco", "gymnasium") if m in sys.modules]
    obs = observations(policy.obs_dim, calls)
    core = DeployCore(policy, deadline_s=1.0, safe_action="zeros")
    now = time.monotonic

    def node_path(x: np.ndarray) -> None:
        t = now()
        core.offer(x, t)
        core.tick(t)

    result = {"act": time_calls(policy.act, obs), "node_path": time_calls(node_path, obs)}
    assert core.counters["actions_policy"] == core.counters["ticks"]
    return {**result, "memory": mem, "heavy_modules": heavy}


def mode_torch(policy_file: str, calls: int) -> dict:
    from safetensors import safe_open
    from safetensors.numpy import load_file

    from acpo_learner.core.policy import Policy

    with safe_open(policy_file, "np") as f:
        metadata = f.metadata()
    policy, _ = Policy.from_message_parts(load_file(policy_file), metadata)
    mem = memory()
    low = np.array([float(v) for v in metadata["action_low"].split(",")])
    high = np.array([float(v) for v in metadata["action_high"].split(",")])
    obs = observations(policy.obs_dim, calls)

    def act(x: np.ndarray) -> None:  # Policy.act then safe_sim_bridge.vector.scale_action
        mean, _ = policy.act(x[None], deterministic=True)
        scaled = low + 0.5 * (np.asarray(mean, np.float64) + 1.0) * (high - low)
        np.clip(scaled, low, high)

    return {"act": time_calls(act, obs), "memory": mem}


def mode_runtime_core(policy_file: str, calls: int) -> dict:
    from acpo_runtime.policy import RuntimePolicy

    policy = RuntimePolicy.load(policy_file)
    policy.act(np.zeros(policy.obs_dim, np.float32))
    return {"memory": memory(), "rclpy": "rclpy" in sys.modules}


def mode_executor(policy_file: str, calls: int) -> dict:
    import acpo_learner.nodes.policy_executor  # noqa: F401

    return {"memory": memory()}


MODES = {
    "runtime": mode_runtime,
    "runtime-core": mode_runtime_core,
    "torch": mode_torch,
    "executor": mode_executor,
}


def run_mode(mode: str, policy_file: Path, calls: int) -> dict:
    result = subprocess.run(
        [sys.executable, __file__, "--mode", mode, f"--policy={policy_file}", f"--calls={calls}"],
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    if result.returncode != 0:
        raise SystemExit(f"{mode} failed:\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def package_mib(names: tuple[str, ...]) -> dict[str, float]:
    """On-disk size of installed top-level packages, MiB (the package directory and any
    ``<name>.libs`` beside it)."""
    import importlib.util

    out = {}
    for name in names:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            continue
        root = Path(next(iter(spec.submodule_search_locations)))
        dirs = [root, *root.parent.glob(f"{name}.libs"), *root.parent.glob(f"{name}_libs")]
        total = sum(p.stat().st_size for d in dirs for p in d.rglob("*") if p.is_file())
        out[name] = total / 2**20
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=20000, help="timed calls per figure")
    parser.add_argument("--mode", choices=sorted(MODES), help=argparse.SUPPRESS)
    parser.add_argument("--policy", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.mode:
        print(json.dumps(MODES[args.mode](args.policy, args.calls)))
        return 0
    print(f"acpo_runtime latency and memory, {args.calls} calls per figure, hidden {HIDDEN}")
    print("(each figure from a fresh interpreter; timings share the machine with its load)\n")
    print(f"{'policy':<12} {'path':<44} {'p50 µs':>8} {'p99 µs':>8} {'mean µs':>8}")
    memories = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (obs_dim, act_dim) in SIZES.items():
            path = Path(tmp) / f"{name}.safetensors"
            write_policy(path, obs_dim, act_dim)
            runtime = run_mode("runtime", path, args.calls)
            torch_side = run_mode("torch", path, args.calls)
            assert not runtime["heavy_modules"], runtime["heavy_modules"]
            rows = (
                ("runtime: RuntimePolicy.act", runtime["act"]),
                ("runtime: DeployCore.offer + tick", runtime["node_path"]),
                ("training: Policy.act(det.) + scale_action", torch_side["act"]),
            )
            for label, t in rows:
                print(f"{name:<12} {label:<44} {t['p50']:8.1f} {t['p99']:8.1f} {t['mean']:8.1f}")
            memories[name] = (runtime["memory"], torch_side["memory"])
        executor = run_mode("executor", path, 1)["memory"]
        core = run_mode("runtime-core", path, 1)
        assert not core["rclpy"]
    print(f"\n{'process (Humanoid-sized policy loaded)':<64} {'RSS MiB':>8} {'peak MiB':>9}")
    runtime_mem, torch_mem = memories["Humanoid"]
    for label, mem in (
        ("acpo_runtime.policy alone (numpy, safetensors)", core["memory"]),
        ("acpo_runtime + deploy_node module (numpy, safetensors, rclpy)", runtime_mem),
        ("torch + acpo_learner.core.policy", torch_mem),
        ("acpo_learner.nodes.policy_executor imported (today's path)", executor),
    ):
        print(f"{label:<64} {mem['VmRSS']:8.1f} {mem['VmHWM']:9.1f}")
    ratio = torch_mem["VmRSS"] / runtime_mem["VmRSS"]
    print(f"\nRSS ratio torch + acpo_learner / runtime + node module: {ratio:.1f}x")
    light = package_mib(("numpy", "safetensors", "rclpy"))
    heavy = package_mib(("torch", "mujoco", "gymnasium"))
    print("\non disk (MiB; rclpy: its own directory, not the ROS 2 C libraries it loads)")
    print("               runtime needs " + ", ".join(f"{k} {v:.0f}" for k, v in light.items()))
    print("               training adds " + ", ".join(f"{k} {v:.0f}" for k, v in heavy.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
