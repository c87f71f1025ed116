"""Every registered algorithm through every entry point: ``acpo-train --algo``, resume from a
checkpoint (exactly as if uninterrupted), ``acpo-eval``, and the learner node's ``algorithm``
parameter in the composed ROS graph (which must reproduce the offline run)."""

from __future__ import annotations

import json

import pytest
import rclpy
from rclpy.context import Context

from acpo_learner.algos import ALGORITHMS
from acpo_learner.cli import evaluate
from acpo_learner.cli import train as train_cli
from acpo_learner.nodes.stack import run_stack
from acpo_learner.runner import RunConfig, read_metrics, strip_timing, train

ALGOS = sorted(ALGORITHMS)


def flags(run_dir, epochs: int, **extra) -> list[str]:
    values = {
        "task": "SafetyToyBudget-v0",
        "num-envs": 2,
        "steps-per-epoch": 200,
        "total-steps": 200 * epochs,
        "update-iters": 2,
        "batch-size": 50,
        "progress": "false",
        "tensorboard": "false",
        "run-dir": run_dir,
        **extra,
    }
    return [f"--{k}={v}" for k, v in values.items()]


def without_timing(records):
    return [
        {k: v for k, v in strip_timing(r).items() if not k.startswith("ros/")} for r in records
    ]


class Interrupt(Exception):
    pass


@pytest.mark.parametrize("algo", ALGOS)
def test_train_interrupt_resume_and_evaluate(tmp_path, algo):
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert train_cli.main([f"--algo={algo}", *flags(whole, 3)]) == 0
    # The same run interrupted after epoch 2, then resumed from its checkpoint by the CLI:
    run, config = train_cli.parse([f"--algo={algo}", *flags(part, 3)])

    def stop_after_two(record):
        if record["epoch"] == 2:
            raise Interrupt

    with pytest.raises(Interrupt):
        train(run, config, on_epoch=stop_after_two)
    assert train_cli.main([f"--algo={algo}", *flags(part, 3, resume="true")]) == 0
    assert without_timing(read_metrics(part)) == without_timing(read_metrics(whole))
    out = tmp_path / "eval.json"
    assert evaluate.main([str(part), "--seeds=2", "--episodes=1", f"--json={out}"]) == 0
    summary = json.loads(out.read_text())
    assert summary["eval/episodes"] == 2 and "eval/cost_mean" in summary


@pytest.mark.parametrize("algo", ALGOS)
def test_the_graph_trains_every_algorithm_like_the_offline_runner(tmp_path, algo):
    config = ALGORITHMS[algo].config_class(
        steps_per_epoch=200, total_steps=400, update_iters=2, batch_size=50
    )

    def rc(name):
        return RunConfig(
            task="SafetyToyBudget-v0",
            algorithm=algo,
            num_envs=2,
            run_dir=str(tmp_path / name),
            progress=False,
            tensorboard=False,
        )

    offline = train(rc("offline"), config)
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        graph = run_stack(rc("graph"), config, f"/every_{algo}", ctx, timeout_sec=120)
    finally:
        rclpy.shutdown(context=ctx)
    assert len(graph) == len(offline) == 2
    for got, want in zip(without_timing(graph), without_timing(offline), strict=True):
        assert got == pytest.approx(want, rel=1e-5, abs=1e-6, nan_ok=True)


@pytest.mark.parametrize(
    ("algo", "extra", "decays"),
    [("acpo", [], False), ("acpo", ["--preset=acpo-code"], True), ("ppo_lag", [], True)],
)
def test_actor_lr_schedule_of_the_defaults(tmp_path, algo, extra, decays):
    """ACPO's default actor LR is constant (its controller acts through the policy's steps
    to the last epoch); its published presets and the baselines decay it linearly to 0."""
    assert train_cli.main([f"--algo={algo}", *extra, *flags(tmp_path, 3)]) == 0
    lrs = [r["train/lr_actor"] for r in read_metrics(tmp_path)]
    # logged before the epoch's decay step: 3e-4, then 2/3 and 1/3 of it
    expected = [3e-4 * (1.0 - e / 3.0) for e in range(3)] if decays else [3e-4] * 3
    assert lrs == pytest.approx(expected)
