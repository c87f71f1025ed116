"""Throughput of the offline stack, measured side by side in one run.

For a task and N vector envs it prints:

1. raw vector-env steps/s with uniform random actions (resets included, as in training);
2. rollout steps/s of the runner: policy inference + stepping + recording;
3. overall training steps/s: rollout + update with the given algorithm config (default ACPO,
   20 000 steps/epoch, minibatch 64, up to 40 passes with KL early stop, 64-64 networks);

and the ratios rollout/raw and training/raw, plus the update's share of the epoch and the
number of passes actually run; ``--breakdown`` adds the µs per vector step spent in ``act``,
the env step and ``record``. ``--tasks-only`` instead reports raw step rate and mean reset
time for every registered task (N = 1).

    python bench/throughput.py --task SafetyHalfCheetahVelocity-v1 --num-envs 8 --epochs 2
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from acpo_learner import config as config_lib
from acpo_learner.algos import get_algorithm
from acpo_learner.core.buffer import Transition
from safe_sim_bridge.tasks import task_ids
from safe_sim_bridge.vector import VectorEnv


def raw_steps_per_second(task: str, num_envs: int, steps: int, seed: int = 0) -> float:
    env = VectorEnv(task, num_envs, seed=seed)
    rng = np.random.default_rng(seed)
    env.reset_epoch(0)
    actions = rng.uniform(-1.0, 1.0, size=(steps // num_envs, num_envs, env.act_dim))
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    elapsed = time.perf_counter() - start
    env.close()
    return (len(actions) * num_envs) / elapsed


def training_run(task: str, num_envs: int, algo_name: str, epochs: int, config_kwargs: dict):
    """``epochs`` epochs of the runner's loop (no checkpoint/metrics I/O); per-epoch timings."""
    env = VectorEnv(task, num_envs, seed=0)
    cls = get_algorithm(algo_name)
    config = cls.config_class(**config_kwargs)
    algo = cls(config, env.obs_dim, env.act_dim, num_envs, env.num_costs, seed=0)
    rows = []
    for _ in range(epochs):
        start = time.perf_counter()
        obs = env.reset_epoch(algo.epoch)
        while not algo.epoch_ready:
            action, logp = algo.act(obs)
            out = env.step(action)
            algo.record(Transition.of_step(obs, action, logp, out))
            obs = out.obs
        rollout = time.perf_counter() - start
        stats = algo.update()
        total = time.perf_counter() - start
        rows.append((rollout, total, stats))
    env.close()
    return config, rows


def rollout_breakdown(task: str, num_envs: int, algo_name: str, config_kwargs: dict) -> dict:
    """One epoch's rollout with each part timed: µs per vector step in ``act``, ``env.step``
    and ``record`` (timer overhead, ~0.1 µs a call, included), and in the whole loop."""
    env = VectorEnv(task, num_envs, seed=0)
    cls = get_algorithm(algo_name)
    config = cls.config_class(**config_kwargs)
    algo = cls(config, env.obs_dim, env.act_dim, num_envs, env.num_costs, seed=0)
    clock = time.perf_counter
    act_s = env_s = record_s = 0.0
    start = clock()
    obs = env.reset_epoch(0)
    while not algo.epoch_ready:
        t0 = clock()
        action, logp = algo.act(obs)
        t1 = clock()
        out = env.step(action)
        t2 = clock()
        algo.record(Transition.of_step(obs, action, logp, out))
        t3 = clock()
        act_s, env_s, record_s = act_s + t1 - t0, env_s + t2 - t1, record_s + t3 - t2
        obs = out.obs
    total = clock() - start
    env.close()
    steps = config.steps_per_epoch // num_envs
    return {
        name: seconds / steps * 1e6
        for name, seconds in (("act", act_s), ("env", env_s), ("record", record_s), ("all", total))
    }


def task_table(steps: int) -> None:
    print(f"{'task':<32} {'steps/s':>10} {'reset ms':>9}")
    for task in task_ids():
        env = VectorEnv(task, 1, seed=0)
        start = time.perf_counter()
        resets = 20
        for e in range(resets):
            env.reset_epoch(e)
        reset_ms = (time.perf_counter() - start) / resets * 1e3
        env.close()
        rate = raw_steps_per_second(task, 1, steps)
        print(f"{task:<32} {rate:>10.0f} {reset_ms:>9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="SafetyHalfCheetahVelocity-v1")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[8, 1])
    parser.add_argument("--algorithm", "--algo", dest="algorithm", default="acpo")
    parser.add_argument("--epochs", type=int, default=2, help="training epochs to time")
    parser.add_argument("--raw-steps", type=int, default=20_000)
    parser.add_argument("--tasks-only", action="store_true")
    parser.add_argument(
        "--breakdown",
        action="store_true",
        help="also time act / env step / record per vector step in one extra rollout",
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="algorithm config overrides, e.g. steps_per_epoch=4000",
    )
    args = parser.parse_args()
    if args.tasks_only:
        task_table(args.raw_steps)
        return
    overrides = dict(item.split("=", 1) for item in args.set)
    cls = get_algorithm(args.algorithm)
    hints = {f: type(v) for f, v in config_lib.to_dict(cls.config_class()).items()}
    config_kwargs = {k: hints[k](v) for k, v in overrides.items()}
    config_kwargs.setdefault("total_steps", 10_000_000)
    print(f"task {args.task}, algorithm {args.algorithm}, overrides {config_kwargs}")
    for n in args.num_envs:
        raw = raw_steps_per_second(args.task, n, args.raw_steps)
        config, rows = training_run(args.task, n, args.algorithm, args.epochs, config_kwargs)
        spe = config.steps_per_epoch
        rollout = spe / np.mean([r[0] for r in rows])
        training = spe / np.mean([r[1] for r in rows])
        update_share = np.mean([1.0 - r[0] / r[1] for r in rows])
        passes = [int(r[2]["policy/passes"]) for r in rows]
        update_s = np.mean([r[1] - r[0] for r in rows])
        minibatches = np.mean([p * -(-spe // config.batch_size) for p in passes])
        print(
            f"N={n:<3} raw {raw:>8.0f} steps/s | rollout {rollout:>8.0f} steps/s "
            f"({rollout / raw:.0%} of raw) | training {training:>6.0f} steps/s "
            f"({training / raw:.1%} of raw) | update {update_share:.0%} of the epoch, "
            f"passes {passes}, {update_s / minibatches * 1e3:.2f} ms/minibatch"
        )
        if args.breakdown:
            us = rollout_breakdown(args.task, n, args.algorithm, config_kwargs)
            print(
                f"N={n:<3} per vector step: act {us['act']:.1f} µs, env {us['env']:.1f} µs, "
                f"record {us['record']:.1f} µs, whole loop {us['all']:.1f} µs "
                f"(raw step {n / raw * 1e6:.1f} µs)"
            )


if __name__ == "__main__":
    main()
