"""The console entry points end to end on the toy task: acpo-train, acpo-eval, acpo-plot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from acpo_learner.cli import evaluate, export, plot, train
from acpo_learner.runner import read_metrics

TOY_FLAGS = [
    "--task",
    "SafetyToyBudget-v0",
    "--num-envs",
    "2",
    "--steps",
    "400",
    "--steps-per-epoch",
    "200",
    "--update-iters",
    "2",
    "--batch-size",
    "50",
    "--cost-limit",
    "10",
    "--progress",
    "false",
]


def test_train_eval_plot(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert train.main([*TOY_FLAGS, "--run-dir", str(run_dir), "--rho", "0.05"]) == 0
    records = read_metrics(run_dir)
    assert [r["epoch"] for r in records] == [1, 2]
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["algorithm_config"]["rho"] == 0.05  # every config field is a flag
    assert meta["algorithm_config"]["cost_limit"] == [10.0]
    assert any(p.name.startswith("events") for p in (run_dir / "tb").iterdir())
    # The per-epoch record has the diagnostics of algorithms.md §1.7 and §2.6.
    for key in (
        "episode/return",
        "episode/cost",
        "jc/used",
        "policy/kl",
        "policy/passes",
        "policy/clip_fraction",
        "policy/entropy",
        "loss/value_cost",
        "adv/cost_std",
        "train/lr_actor",
        "time/fps",
        "acpo/lambda",
        "acpo/xi",
        "acpo/w",
        "acpo/cost_target",
        "acpo/xi_branch",
        "acpo/sigma",
    ):
        assert key in records[-1], key

    assert (
        evaluate.main(
            [
                str(run_dir),
                "--seeds",
                "2",
                "--episodes",
                "3",
                "--json",
                str(tmp_path / "eval.json"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "acpo on SafetyToyBudget-v0, epoch 2" in out
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["eval/episodes"] == 6.0
    assert summary["eval/length_mean"] == 50.0
    assert "policy" not in summary  # the deterministic protocol

    # A policy file, and a results record (policy file beside run.json, no checkpoint),
    # evaluate to the same numbers as the run directory.
    record = tmp_path / "record"
    record.mkdir()
    assert export.main([str(run_dir), "--out", str(record / "policy.safetensors")]) == 0
    (record / "run.json").write_text((run_dir / "run.json").read_text())
    for source in (record, record / "policy.safetensors"):
        out = tmp_path / "eval_record.json"
        argv = [str(source), "--seeds", "2", "--episodes", "3", "--json", str(out)]
        assert evaluate.main(argv) == 0
        assert json.loads(out.read_text()) == summary
    capsys.readouterr()

    stochastic = tmp_path / "eval_stochastic.json"
    assert (
        evaluate.main([str(run_dir), "--episodes", "1", "--stochastic", "--json", str(stochastic)])
        == 0
    )
    assert "stochastic policy" in capsys.readouterr().out
    assert json.loads(stochastic.read_text())["policy"] == "stochastic"

    png = tmp_path / "curves.png"
    assert plot.main([str(run_dir), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_flag_values_are_clear_errors(tmp_path, capsys):
    assert train.main([*TOY_FLAGS, "--run-dir", str(tmp_path), "--clip", "-1"]) == 2
    assert "clip=-1.0 is below its minimum" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--algo", "nope"])


def test_stochastic_evaluation_samples_repeatably():
    """--stochastic samples the actions from each evaluation seed's own stream: two runs agree
    to the bit, and they differ from the mean action's episodes."""
    from acpo_learner.core.policy import Policy
    from acpo_learner.evaluation import evaluate as run_protocol

    policy = Policy(60, 2, (8,), obs_clip=5.0)

    def returns(deterministic):
        return run_protocol(
            policy,
            "SafetyPointGoal1-v0",
            seeds=2,
            episodes=1,
            max_episode_steps=30,
            deterministic=deterministic,
        ).returns

    sampled = returns(False)
    assert np.array_equal(sampled, returns(False))
    assert np.array_equal(returns(True), returns(True))
    assert not np.array_equal(sampled, returns(True))


def test_eval_records_rendered_frames(tmp_path):
    """The evaluator hands every rendered frame of a navigation task to the video writer."""
    import imageio.v2 as imageio

    from acpo_learner.core.policy import Policy
    from acpo_learner.evaluation import evaluate as run_protocol

    frames = []
    try:
        result = run_protocol(
            Policy(60, 2, (8,), obs_clip=5.0),
            "SafetyPointGoal1-v0",
            seeds=1,
            episodes=1,
            frame_callback=frames.append,
            render_mode="rgb_array",
            max_episode_steps=20,
        )
    except RuntimeError as error:  # no offscreen GL backend on this machine
        pytest.skip(f"no offscreen rendering: {error}")
    assert result.lengths.tolist() == [[20]]
    assert len(frames) == 20 and frames[0].ndim == 3 and frames[0].std() > 0
    gif = tmp_path / "episode.gif"
    with imageio.get_writer(gif, duration=33.0, loop=0) as writer:
        for frame in frames:
            writer.append_data(frame)
    assert gif.read_bytes()[:6] == b"GIF89a"


def test_plot_labels_name_the_settings_in_which_runs_of_one_algorithm_differ():
    def key(algo, **config):
        base = {"rho": 0.01, "lambda_lr": 0.0002, "total_steps": 1000, "clip": 0.2}
        items = {**base, **config} if algo == "acpo" else {"clip": 0.2}
        return (algo, "T", tuple(sorted((k, json.dumps(v)) for k, v in items.items())))

    keys = [key("acpo"), key("acpo", rho=0.1, lambda_lr=0.01), key("ppo_lag")]
    labels = plot.group_labels(keys)
    assert labels[keys[0]] == "acpo lambda_lr=0.0002 rho=0.01"
    assert labels[keys[1]] == "acpo lambda_lr=0.01 rho=0.1"
    assert labels[keys[2]] == "ppo_lag"  # one configuration: the name alone


def test_preset_flag_gives_the_named_acpo_settings_and_flags_override_it():
    from acpo_learner.algos.acpo import preset_config
    from acpo_learner.cli.train import parse

    _, config = parse(["--preset", "acpo-code", "--run-dir", "runs/x"])
    assert config == preset_config("acpo-code")
    _, config = parse(["--preset", "paper", "--rho", "0.2", "--run-dir", "runs/x"])
    assert config.rho == 0.2 and config.admm_update == "per_pass"
    _, config = parse(["--run-dir", "runs/x"])
    assert config == preset_config("default")


def test_plot_groups_runs_that_differ_only_in_how_they_were_computed(tmp_path):
    """grad_backend / torch_threads change float rounding, not the configuration."""
    for name, extra in (("a", {}), ("b", {"grad_backend": "hand"}), ("c", {"torch_threads": 2})):
        run = tmp_path / name
        run.mkdir()
        config = {"cost_limit": [25.0], "rho": 0.1, **extra}
        meta = {"algorithm": "acpo", "run": {"task": "T"}, "algorithm_config": config}
        (run / "run.json").write_text(json.dumps(meta))
        record = {"epoch": 1, "train/env_steps": 10, "episode/return": 1.0, "episode/cost": 2.0}
        (run / "metrics.jsonl").write_text(json.dumps(record) + "\n")
    groups, _ = plot.load_groups(
        [str(tmp_path / n) for n in "abc"], "episode/return", "episode/cost"
    )
    assert len(groups) == 1 and len(next(iter(groups.values()))) == 3
