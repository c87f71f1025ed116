"""The minibatch step against its arithmetic floor, for each ``grad_backend``.

A step of the PPO loop is ~6 MFLOP for the spec's 64-64 actor and critics (forward, backward
and Adam). This prints, in one process:

* **floor**: the step's matrix products alone (the forward and backward products of the actor
  and of the stacked critics, at the step's shapes), back to back with preallocated outputs:
  what one core needs for the arithmetic, with the least overhead torch allows;
* each backend's whole step (``hand``, ``autograd``, ``compiled``), measured on one recorded
  epoch of the task with the algorithm's own loss (KL early stop off, so every pass runs),
  excluding the first pass (compilation, warm-up);

as µs per minibatch, GFLOP/s and the ratio to the floor. Backends are timed alternately,
``--reps`` times each.

    python bench/update_floor.py --algorithm acpo --task SafetyHalfCheetahVelocity-v1
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import torch

from acpo_learner.algos import get_algorithm
from acpo_learner.runner import rollout_epoch
from safe_sim_bridge.vector import VectorEnv


def step_flops(obs_dim: int, act_dim: int, hidden: tuple[int, ...], heads: int, b: int) -> int:
    """Multiply-adds x 2 of the step's matrix products: forward, weight and input gradients."""
    actor = [obs_dim, *hidden, act_dim]
    critic = [obs_dim, *hidden, 1]
    fwd = sum(i * o for i, o in itertools.pairwise(actor))
    fwd += heads * sum(i * o for i, o in itertools.pairwise(critic))
    return 2 * b * fwd * 3  # forward, dL/dW and dL/dx (the first layer's dL/dx is skipped)


def matmul_floor(obs_dim: int, act_dim: int, hidden: tuple[int, ...], heads: int, b: int,
                 seconds: float = 2.0) -> float:  # fmt: skip
    """µs per minibatch for the step's matrix products alone."""
    g = torch.Generator().manual_seed(0)

    def r(*shape):
        return torch.randn(*shape, generator=g)

    sizes = [obs_dim, *hidden, act_dim]
    csizes = [obs_dim, *hidden, 1]
    a_w = [r(i, o) for i, o in itertools.pairwise(sizes)]
    a_x = [r(b, i) for i in sizes[:-1]]
    a_g = [r(b, o) for o in sizes[1:]]
    a_out = [r(b, o) for o in sizes[1:]]
    a_gw = [torch.empty_like(w) for w in a_w]
    a_gx = [r(b, i) for i in sizes[:-1]]
    c_w = [r(heads, i, o) for i, o in itertools.pairwise(csizes)]
    c_x = [r(heads, b, i) for i in csizes[:-1]]
    c_g = [r(heads, b, o) for o in csizes[1:]]
    c_out = [r(heads, b, o) for o in csizes[1:]]
    c_gw = [torch.empty_like(w) for w in c_w]
    c_gx = [r(heads, b, i) for i in csizes[:-1]]

    def once() -> None:
        for i, w in enumerate(a_w):
            torch.mm(a_x[i], w, out=a_out[i])
            torch.mm(a_x[i].T, a_g[i], out=a_gw[i])
            if i:
                torch.mm(a_g[i], w.T, out=a_gx[i])
        for i, w in enumerate(c_w):
            torch.bmm(c_x[i], w, out=c_out[i])
            torch.bmm(c_x[i].transpose(1, 2), c_g[i], out=c_gw[i])
            if i:
                torch.bmm(c_g[i], w.transpose(1, 2), out=c_gx[i])

    for _ in range(200):
        once()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            once()
        n += 100
    return (time.perf_counter() - start) / n * 1e6


def recorded_algorithm(algorithm: str, task: str, backend: str, passes: int):
    """A learner of ``algorithm`` with one recorded epoch of ``task`` (seed 0)."""
    env = VectorEnv(task, 8, seed=0)
    cls = get_algorithm(algorithm)
    fields = {f for f in cls.config_class.__dataclass_fields__}
    kwargs = {"grad_backend": backend, "update_iters": passes, "total_steps": 10_000_000}
    if "kl_early_stop" in fields:
        kwargs["kl_early_stop"] = False
    config = cls.config_class(**kwargs)
    algo = cls(config, env.obs_dim, env.act_dim, 8, env.num_costs, seed=0)
    rollout_epoch(algo, env)
    return algo, env


def time_backend(algorithm: str, task: str, backend: str, passes: int) -> float:
    """µs per minibatch of the policy loop on one recorded epoch, timed from the end of the
    first pass (which compiles, for ``compiled``) to the end of the last."""
    torch.set_flush_denormal(True)
    algo, env = recorded_algorithm(algorithm, task, backend, passes)
    core = algo.core
    batch, _ = core.prepare_batch()
    marks: list[float] = []
    core.policy_loop(
        batch,
        getattr(algo, "loss", None),
        on_pass_end=lambda _: marks.append(time.perf_counter()),
        consts=_consts(algo),
    )
    env.close()
    minibatches = (passes - 1) * -(-batch.size // core.config.batch_size)
    return (marks[-1] - marks[0]) / minibatches * 1e6


def _consts(algo) -> tuple[torch.Tensor, ...]:
    """Per-epoch constants of the algorithm's loss (zeros: the arithmetic is what counts)."""
    name = algo.name
    k = algo.core.num_costs
    if name == "acpo":
        return torch.zeros(k), torch.tensor(5.0)
    if name == "p3o":
        return (torch.zeros(k),)
    return ()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algorithm", "--algo", default="acpo")
    parser.add_argument("--task", default="SafetyHalfCheetahVelocity-v1")
    parser.add_argument("--backends", nargs="+", default=["hand", "autograd", "compiled"])
    parser.add_argument("--passes", type=int, default=5, help="passes timed (first excluded)")
    parser.add_argument("--reps", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    probe, env = recorded_algorithm(args.algorithm, args.task, "hand", 1)
    cfg = probe.core.config
    heads = 1 + probe.core.num_costs
    obs_dim, act_dim, b = env.obs_dim, env.act_dim, cfg.batch_size
    env.close()
    flops = step_flops(obs_dim, act_dim, tuple(cfg.actor_hidden), heads, b)
    floor = np.median([matmul_floor(obs_dim, act_dim, tuple(cfg.actor_hidden), heads, b)
                       for _ in range(3)])  # fmt: skip
    print(
        f"{args.algorithm} on {args.task}: obs {obs_dim}, act {act_dim}, minibatch {b}, "
        f"{heads} critic heads, {flops / 1e6:.2f} MFLOP of matrix products per step"
    )
    print(f"floor (matrix products only)   {floor:7.0f} µs  {flops / floor / 1e3:5.1f} GFLOP/s")
    results: dict[str, list[float]] = {name: [] for name in args.backends}
    for _ in range(args.reps):
        for name in args.backends:
            results[name].append(time_backend(args.algorithm, args.task, name, args.passes))
    for name, values in results.items():
        us = float(np.median(values))
        reps = ", ".join(f"{v:.0f}" for v in values)
        print(
            f"{name:<10} whole step            {us:7.0f} µs  {flops / us / 1e3:5.1f} GFLOP/s  "
            f"{us / floor:4.1f}x the floor  (reps: {reps})"
        )


if __name__ == "__main__":
    main()
