"""Checkpoints (safetensors + JSON, atomic), exact resume, and seed determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from acpo_learner.algos.acpo import ACPOConfig
from acpo_learner.core import checkpoint
from acpo_learner.runner import (
    RunConfig,
    latest_checkpoint,
    load_algorithm,
    read_metrics,
    strip_timing,
    train,
)

EPOCHS = 4


def _configs(run_dir, seed=0, **run_kw):
    run = RunConfig(
        task="SafetyToyBudget-v0",
        num_envs=2,
        seed=seed,
        run_dir=str(run_dir),
        progress=False,
        tensorboard=False,
        **run_kw,
    )
    algo = ACPOConfig(
        total_steps=200 * EPOCHS,
        steps_per_epoch=200,
        batch_size=50,
        update_iters=3,
        cost_limit=(10.0,),
    )
    return run, algo


def test_state_round_trip_is_exact(tmp_path):
    state = {
        "w": torch.randn(3, 4),
        "nested": {"list": [torch.arange(3), np.ones(2), 1.5, "text", None, True]},
        "rng": torch.Generator().manual_seed(3).get_state(),
    }
    checkpoint.save(tmp_path / "ckpt", state, {"note": "x"})
    loaded, meta = checkpoint.load(tmp_path / "ckpt")
    assert meta == {"note": "x"}
    torch.testing.assert_close(loaded["w"], state["w"])
    assert loaded["nested"]["list"][0].tolist() == [0, 1, 2]
    np.testing.assert_array_equal(loaded["nested"]["list"][1], np.ones(2))
    assert loaded["nested"]["list"][2:] == [1.5, "text", None, True]
    assert torch.equal(loaded["rng"], state["rng"])
    # The JSON part is plain data (no pickle anywhere).
    document = json.loads((tmp_path / "ckpt" / checkpoint.STATE_FILE).read_text())
    assert document["format"] == checkpoint.FORMAT


def test_crash_during_save_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    checkpoint.save(tmp_path / "ckpt", {"w": torch.zeros(2)})

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save(tmp_path / "ckpt", {"w": torch.ones(2)})
    loaded, _ = checkpoint.load(tmp_path / "ckpt")
    assert loaded["w"].tolist() == [0.0, 0.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temp leftovers


def test_unsupported_leaf_is_a_clear_error(tmp_path):
    with pytest.raises(TypeError, match="cannot checkpoint a set at /bad"):
        checkpoint.save(tmp_path / "ckpt", {"bad": {1, 2}})


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    run, algo = _configs(tmp_path / "full")
    full = [strip_timing(r) for r in train(run, algo)]
    assert len(full) == EPOCHS

    run, algo = _configs(tmp_path / "split", keep_checkpoints=10)

    class Stop(Exception):
        pass

    def stop_after_two(record):
        if record["epoch"] == 2:
            raise Stop

    with pytest.raises(Stop):
        train(run, algo, on_epoch=stop_after_two)  # interrupted after 2 epochs
    assert latest_checkpoint(run.run_dir).name == "epoch_000002"
    resumed_run, _ = _configs(tmp_path / "split", resume=True)
    train(resumed_run, algo)
    split = [strip_timing(r) for r in read_metrics(tmp_path / "split")]
    assert [r["epoch"] for r in split] == [1, 2, 3, 4]
    assert split == full
    # And the parameters agree too.
    a, _ = load_algorithm(tmp_path / "full")
    b, _ = load_algorithm(tmp_path / "split")
    for pa, pb in zip(a.core.actor.parameters(), b.core.actor.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_same_seed_same_metrics_other_seed_different(tmp_path):
    first = [strip_timing(r) for r in train(*_configs(tmp_path / "a", seed=3))]
    second = [strip_timing(r) for r in train(*_configs(tmp_path / "b", seed=3))]
    other = [strip_timing(r) for r in train(*_configs(tmp_path / "c", seed=4))]
    assert first == second
    assert first != other


def test_load_algorithm_rebuilds_the_policy(tmp_path):
    run, algo = _configs(tmp_path / "run")
    train(run, algo)
    restored, meta = load_algorithm(tmp_path / "run")
    assert meta["algorithm"] == "acpo" and meta["epoch"] == EPOCHS
    assert restored.epoch == EPOCHS
    obs = np.zeros((3, 2), np.float32)
    action, _ = restored.act(obs, deterministic=True)
    assert action.shape == (3, 2)
