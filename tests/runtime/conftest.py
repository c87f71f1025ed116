"""Shared fixtures of the runtime tests: one real (tiny) training run and its policy file."""

from __future__ import annotations

from pathlib import Path

import pytest

from acpo_learner.algos import get_algorithm
from acpo_learner.runner import RunConfig, train

TASK = "SafetyToyBudget-v0"
NUM_ENVS = 2


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run directory of two epochs of ACPO on the toy task (a real ``acpo-train`` run)."""
    run_dir = tmp_path_factory.mktemp("runtime") / "run"
    cls = get_algorithm("acpo")
    config = cls.config_class(
        steps_per_epoch=200, total_steps=400, update_iters=2, batch_size=50, cost_limit=(10.0,)
    )
    run = RunConfig(
        task=TASK,
        algorithm="acpo",
        seed=4,
        num_envs=NUM_ENVS,
        run_dir=str(run_dir),
        progress=False,
        tensorboard=False,
    )
    train(run, config)
    return run_dir


@pytest.fixture(scope="session")
def exported(trained_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``acpo-export`` of :func:`trained_run`."""
    from acpo_learner.cli import export

    out = tmp_path_factory.mktemp("exported") / "policy.safetensors"
    assert export.main([str(trained_run), "--out", str(out)]) == 0
    return out
