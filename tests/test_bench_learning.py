"""bench/learning.py: resume decisions, table aggregation, metric fallbacks, --set filtering.

Everything but the last test works on fake run directories (metrics.jsonl lines, latest.json)
written here; the last one is a tiny end-to-end run on the toy task.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_learning", ROOT / "bench" / "learning.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def record(epoch, ret, cost, fps=100.0, **extra):
    return {
        "epoch": epoch,
        "episode/return": -1.0,  # window means: must not be used while epoch means exist
        "episode/cost": -1.0,
        "episode/count_epoch": 3.0,
        "episode/return_epoch": ret,
        "episode/cost_epoch": cost,
        "train/env_steps": 100.0 * epoch,
        "time/fps": fps,
        **extra,
    }


def write_run(run_dir: Path, records, checkpoint_epoch=None, cost_limit=(25.0,), algo="ppo"):
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    meta = {
        "algorithm": algo,
        "run": {"task": "FakeTask-v0"},
        "algorithm_config": {"cost_limit": list(cost_limit)},
    }
    (run_dir / "run.json").write_text(json.dumps(meta))
    if checkpoint_epoch is not None:
        name = f"epoch_{checkpoint_epoch:06d}"
        (run_dir / "checkpoints" / name).mkdir(parents=True)
        pointer = {"epoch": checkpoint_epoch, "path": name}
        (run_dir / "checkpoints" / "latest.json").write_text(json.dumps(pointer))


# --------------------------------------------------------------------------- resume decision


def test_final_epoch_matches_the_runner(bench):
    assert bench.final_epoch(1_000_000, 20_000) == 50
    assert bench.final_epoch(1_000_001, 20_000) == 51
    assert bench.final_epoch(10, 20_000) == 1


def test_run_state_done_resume_fresh(bench, tmp_path):
    target = 4
    assert bench.run_state(tmp_path / "missing", target) == "fresh"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert bench.run_state(empty, target) == "fresh"

    done = tmp_path / "done"
    write_run(done, [record(e, 1.0, 0.0) for e in range(1, 5)], checkpoint_epoch=4)
    assert bench.run_state(done, target) == "done"
    assert bench.run_state(done, 3) == "done"  # beyond the budget counts as done
    assert bench.run_state(done, 5) == "resume"  # a longer budget continues it

    short = tmp_path / "short"
    write_run(short, [record(e, 1.0, 0.0) for e in range(1, 3)], checkpoint_epoch=2)
    assert bench.run_state(short, target) == "resume"

    # metrics but no checkpoint (died before the first one), or a dangling pointer: fresh
    no_ckpt = tmp_path / "no_ckpt"
    write_run(no_ckpt, [record(1, 1.0, 0.0)])
    assert bench.run_state(no_ckpt, target) == "fresh"
    dangling = tmp_path / "dangling"
    write_run(dangling, [record(1, 1.0, 0.0)], checkpoint_epoch=1)
    (dangling / "checkpoints" / "epoch_000001").rmdir()
    assert bench.run_state(dangling, target) == "fresh"

    # metrics alone decide "done", even without a checkpoint
    done_no_ckpt = tmp_path / "done_no_ckpt"
    write_run(done_no_ckpt, [record(e, 1.0, 0.0) for e in range(1, 5)])
    assert bench.run_state(done_no_ckpt, target) == "done"


def test_an_option_added_after_a_run_counts_as_its_default(bench, tmp_path):
    write_run(tmp_path, [record(1, 1.0, 0.0)], cost_limit=(25.0,))  # its config lacks the mask
    expected = {"cost_limit": [25.0], "focops_mask": "per_state"}
    defaults = {"cost_limit": [25.0], "focops_mask": "per_state"}
    assert bench.config_mismatch(tmp_path, expected, defaults) == []
    assert bench.config_mismatch(tmp_path, expected) == ["focops_mask"]  # no defaults known
    other = {**expected, "focops_mask": "omnisafe"}  # the old run had the default
    assert bench.config_mismatch(tmp_path, other, defaults) == ["focops_mask"]
    assert bench.config_mismatch(tmp_path, {**expected, "cost_limit": [10.0]}, defaults) == [
        "cost_limit"
    ]


def test_torn_metrics_line_is_skipped(bench, tmp_path):
    write_run(tmp_path, [record(1, 1.0, 0.0)])
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"epoch": 2, "episode/ret')
    assert [r["epoch"] for r in bench.read_records(tmp_path)] == [1]


# --------------------------------------------------------------------------- aggregation


def test_summarize_run_last_epochs_within_the_budget(bench):
    records = [record(e, 10.0 * e, float(e), fps=50.0 * e) for e in range(1, 7)]
    result = bench.summarize_run(records, seed=0, target_epoch=5, last_n=2)
    assert result.finished and result.epochs == 5
    assert result.ret == pytest.approx(45.0)  # epochs 4, 5 (epoch 6 is past the budget)
    np.testing.assert_allclose(result.cost, [4.5])
    assert result.fps == pytest.approx(150.0)  # mean over epochs 1..5
    partial = bench.summarize_run(records[:3], seed=1, target_epoch=5, last_n=2)
    assert not partial.finished and partial.epochs == 3
    assert partial.ret == pytest.approx(25.0)


def fake_bench(tmp_path: Path, task="FakeTask-v0") -> Path:
    out = tmp_path / "out"
    # ppo: 4-epoch budget (steps 400, steps_per_epoch 100), last 2 epochs averaged.
    # seed0: returns 35 (30, 40), costs 25 (20, 30), fps 100; eval 100 / cost 4.
    # seed1: returns 60 (50, 70), costs 15 (10, 20), fps 200; eval 80 / cost 8.
    # seed2: only 2 epochs (unfinished) -> not in the table unless --include-partial.
    base = out / task / "ppo"
    write_run(
        base / "seed0",
        [record(1, 10, 50, 100), record(2, 20, 40, 100), record(3, 30, 20, 100),
         record(4, 40, 30, 100)],
        checkpoint_epoch=4,
    )  # fmt: skip
    write_run(
        base / "seed1",
        [record(1, 0, 0, 200), record(2, 0, 0, 200), record(3, 50, 10, 200),
         record(4, 70, 20, 200)],
        checkpoint_epoch=4,
    )  # fmt: skip
    write_run(base / "seed2", [record(1, 1000, 0, 300), record(2, 1000, 0, 300)], 2)
    for seed, ret, cost in ((0, 100.0, 4.0), (1, 80.0, 8.0)):
        summary = {"eval/return_mean": ret, "eval/return_std": 1.0, "eval/cost_mean": cost}
        path = base / f"seed{seed}" / "eval_epoch000004_2x3.json"
        path.write_text(json.dumps(summary))
    # ppo_lag: one finished seed (of 3 requested), two constraints (per-constraint keys)
    lag = [
        {**record(e, 5.0 * e, 0.0), "episode/cost_epoch/0": float(e), "episode/cost_epoch/1": 2.0}
        for e in range(1, 5)
    ]
    for r in lag:
        del r["episode/cost_epoch"]
    write_run(out / task / "ppo_lag" / "seed0", lag, 4, cost_limit=(25.0, 10.0), algo="ppo_lag")
    return out


def table_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("| algorithm"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


REPORT = [
    "--report-only", "--no-plot", "--algos", "ppo", "ppo_lag", "--seeds", "0", "1", "2",
    "--steps", "400", "--set", "steps_per_epoch=100", "--last-epochs", "2",
    "--eval-seeds", "2", "--eval-episodes", "3",
]  # fmt: skip


def test_table_mean_std_over_seeds(bench, tmp_path, capsys):
    out = fake_bench(tmp_path)
    assert bench.main([*REPORT, "--out", str(out)]) == 0  # tasks discovered under --out
    text = (out / "FakeTask-v0" / "results.md").read_text()
    rows = table_rows(text)
    assert table_rows(capsys.readouterr().out) == rows  # printed as well
    # seeds 0, 1: EpRet mean(35, 60) = 47.5, std 12.5; EpCost mean(25, 15) = 20, std 5;
    # eval EpRet mean(100, 80) = 90 ± 10, eval EpCost mean(4, 8) = 6 ± 2; steps/s 150.
    assert rows["ppo"] == [
        "47.5 ± 12.5", "20.0 ± 5.0", "25", "2/3", "90.0 ± 10.0", "6.00 ± 2.00", "150",
    ]  # fmt: skip
    # two constraints: epochs 3, 4 -> cost/0 = 3.5, cost/1 = 2; return (15 + 20) / 2 = 17.5
    lag_row = ["17.5 ± 0.0", "3.50 ± 0.00 / 2.00 ± 0.00", "25 / 10", "1/3", "—", "—", "100"]
    assert rows["ppo_lag"] == lag_row
    assert "python bench/learning.py --report-only" in text
    summary = (out / "summary.md").read_text()
    assert "## Learning: FakeTask-v0, 400 steps" in summary and rows["ppo"][0] in summary


def test_table_include_partial(bench, tmp_path):
    out = fake_bench(tmp_path)
    argv = [*REPORT, "--out", str(out), "--tasks", "FakeTask-v0", "--include-partial"]
    assert bench.main(argv) == 0
    rows = table_rows((out / "FakeTask-v0" / "results.md").read_text())
    # + seed2 (1000 over its last 2 epochs): mean(35, 60, 1000) = 365, std of the three
    expected = np.array([35.0, 60.0, 1000.0])
    assert rows["ppo"][0] == f"{expected.mean():.0f} ± {expected.std():.0f}"
    assert rows["ppo"][3] == "2/3 (+1 partial, ep. 2+)"
    assert rows["ppo"][4] == "90.0 ± 10.0 (2 seeds)"  # no eval for the partial run


def test_fallback_keys(bench):
    # no current-epoch keys: window means
    window_only = {"epoch": 1, "episode/return": 7.0, "episode/cost": 3.0}
    assert bench.record_return(window_only) == 7.0
    np.testing.assert_allclose(bench.record_cost(window_only), [3.0])
    # an epoch without a finished episode: its epoch means are 0 placeholders, use the window
    empty_epoch = record(1, 0.0, 0.0, **{"episode/count_epoch": 0.0})
    assert bench.record_return(empty_epoch) == -1.0
    np.testing.assert_allclose(bench.record_cost(empty_epoch), [-1.0])
    # per-constraint keys, epoch and window flavours
    multi = {
        "epoch": 1,
        "episode/return_epoch": 2.0,
        "episode/cost_epoch/0": 1.0,
        "episode/cost_epoch/1": 5.0,
        "episode/cost_discounted_epoch/0": 99.0,
    }
    assert bench.record_return(multi) == 2.0
    np.testing.assert_allclose(bench.record_cost(multi), [1.0, 5.0])
    window_multi = {
        "epoch": 1,
        "episode/return": 2.0,
        "episode/cost/0": 4.0,
        "episode/cost/1": 6.0,
    }
    np.testing.assert_allclose(bench.record_cost(window_multi), [4.0, 6.0])
    with pytest.raises(KeyError):
        bench.record_cost({"epoch": 1, "episode/return": 0.0})


def test_read_eval_keys(bench, tmp_path):
    path = tmp_path / "eval.json"
    path.write_text(json.dumps({"eval/return_mean": 3.0, "eval/cost_mean/0": 1.0,
                                "eval/cost_mean/1": 2.0}))  # fmt: skip
    ret, cost = bench.read_eval(path)
    assert ret == 3.0
    np.testing.assert_allclose(cost, [1.0, 2.0])
    assert bench.read_eval(tmp_path / "missing.json") is None


# --------------------------------------------------------------------------- --set


def test_overrides_go_only_to_algorithms_with_the_field(bench):
    algos = ["acpo", "ppo", "ppo_lag", "cpo"]
    raw = bench.parse_set(
        ["lambda_lr=0.01", "steps_per_epoch=200", "cost_limit=25,10", "cg_iters=7",
         "tensorboard=false", "lr_decay=off"]
    )  # fmt: skip
    per_algo, run = bench.filter_overrides(raw, algos)
    common = {"steps_per_epoch": 200, "cost_limit": (25.0, 10.0), "lr_decay": False}
    assert per_algo["acpo"] == {"lambda_lr": 0.01, **common}
    assert per_algo["ppo_lag"] == {"lambda_lr": 0.01, **common}
    assert per_algo["ppo"] == common
    assert per_algo["cpo"] == {**common, "cg_iters": 7}
    assert run == {"tensorboard": False}
    assert isinstance(per_algo["ppo"]["steps_per_epoch"], int)
    # the values build valid configs, and become acpo-train flags
    cfg = bench.algorithm_config("cpo", per_algo["cpo"], steps=1000)
    assert cfg.cg_iters == 7 and cfg.total_steps == 1000
    assert bench.flag_args({**per_algo["ppo"], **run}) == [
        "--steps-per-epoch", "200", "--cost-limit", "25.0", "10.0", "--lr-decay", "false",
        "--tensorboard", "false",
    ]  # fmt: skip


def test_override_errors(bench):
    with pytest.raises(ValueError, match="no selected algorithm"):
        bench.filter_overrides({"lambda_lr": "0.1"}, ["ppo", "cpo"])
    with pytest.raises(ValueError, match="no selected algorithm"):
        bench.filter_overrides({"not_a_field": "1"}, ["acpo"])
    for managed in ("seed", "total_steps", "run_dir", "resume", "num_envs"):
        with pytest.raises(ValueError, match="set by the bench"):
            bench.filter_overrides({managed: "1"}, ["ppo"])
    with pytest.raises(ValueError):
        bench.filter_overrides({"steps_per_epoch": "lots"}, ["ppo"])
    with pytest.raises(ValueError):
        bench.parse_set(["steps_per_epoch"])
    with pytest.raises(ValueError):  # range checks of the config itself
        bench.algorithm_config("ppo", {"steps_per_epoch": 0}, steps=10)


def test_cli_rejects_bad_sets(bench, tmp_path, capsys):
    with pytest.raises(SystemExit):
        bench.main(
            ["--tasks", "T", "--algos", "ppo", "--set", "lambda_lr=1", "--out", str(tmp_path)]
        )
    assert "no selected algorithm" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # steps_per_epoch must divide into the vector envs
        bench.main(["--tasks", "T", "--algos", "ppo", "--num-envs", "3", "--out", str(tmp_path)])
    assert "not a multiple" in capsys.readouterr().err


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_toy_end_to_end_and_skip_when_done(bench, tmp_path, capsys):
    out = tmp_path / "runs"
    argv = [
        "--tasks", "SafetyToyBudget-v0", "--algos", "ppo", "ppo_lag", "--seeds", "0",
        "--steps", "400", "--num-envs", "2", "--set", "steps_per_epoch=200",
        "--set", "update_iters=1", "--set", "tensorboard=false", "--eval-episodes", "0",
        "--last-epochs", "2", "--jobs", "2", "--out", str(out), "--no-plot",
    ]  # fmt: skip
    assert bench.main(argv) == 0
    for algo in ("ppo", "ppo_lag"):
        run_dir = out / "SafetyToyBudget-v0" / algo / "seed0"
        assert [r["epoch"] for r in bench.read_records(run_dir)] == [1, 2]
        assert bench.run_state(run_dir, 2) == "done"
        assert "--progress false" in (run_dir / "train.log").read_text()
    rows = table_rows((out / "SafetyToyBudget-v0" / "results.md").read_text())
    assert set(rows) == {"ppo", "ppo_lag"} and rows["ppo"][3] == "1/1"
    capsys.readouterr()
    assert bench.main(argv) == 0  # everything done: nothing is trained again
    assert "2 already done, 0 to train" in capsys.readouterr().out


def test_results_records_redraw_the_table(bench, tmp_path, capsys):
    """--results copies each finished run's record (metrics, run.json, final policy,
    evaluation; no checkpoints, no TensorBoard), and --report-only over it rebuilds the same
    table, with the evaluation and the paper-layout block."""
    from safetensors import safe_open
    from safetensors.numpy import load_file

    from acpo_learner.core.policy import Policy

    out, results = tmp_path / "runs", tmp_path / "results"
    common = [
        "--tasks", "SafetyToyBudget-v0", "--algos", "ppo_lag", "--seeds", "0", "--steps", "400",
        "--num-envs", "2", "--set", "steps_per_epoch=200", "--set", "update_iters=1",
        "--eval-seeds", "2", "--eval-episodes", "2", "--last-epochs", "2", "--no-plot",
    ]  # fmt: skip
    assert bench.main([*common, "--jobs", "1", "--out", str(out), "--results", str(results)]) == 0
    record = results / "SafetyToyBudget-v0" / "ppo_lag" / "seed0"
    names = sorted(p.name for p in record.iterdir())
    assert names == [
        "eval_epoch000002_2x2.json",
        "metrics.jsonl",
        "policy.safetensors",
        "run.json",
    ]
    assert [r["epoch"] for r in bench.read_records(record)] == [1, 2]
    with safe_open(str(record / "policy.safetensors"), "np") as f:
        metadata = f.metadata()
    assert metadata["task"] == "SafetyToyBudget-v0" and metadata["epoch"] == "2"
    policy, seed = Policy.from_message_parts(
        load_file(str(record / "policy.safetensors")), metadata
    )
    assert seed == 0 and policy.obs_dim == int(metadata["obs_dim"])
    # A record dir that holds another run's policy (a cell retrained with new defaults) gets
    # this run's, when the finished run is exported again.
    exported = (record / "policy.safetensors").read_bytes()
    (record / "policy.safetensors").write_bytes(b"an older run's policy")
    assert bench.main([*common, "--jobs", "1", "--out", str(out), "--results", str(results)]) == 0
    assert (record / "policy.safetensors").read_bytes() == exported
    table_runs = table_rows((out / "SafetyToyBudget-v0" / "results.md").read_text())
    capsys.readouterr()
    assert bench.main([*common, "--out", str(results), "--report-only"]) == 0
    text = (results / "SafetyToyBudget-v0" / "results.md").read_text()
    assert table_rows(text)["ppo_lag"][:6] == table_runs["ppo_lag"][:6]
    assert table_rows(text)["ppo_lag"][5] != "—"  # the evaluation was found without checkpoints
    assert "| Reward |" in text and "| Cost (<25) |" in text
    # A fresh clone on another machine (an empty --out) takes a finished record as done:
    # the campaign trains nothing again and reports the same row from the record.
    capsys.readouterr()
    elsewhere = tmp_path / "elsewhere"
    assert (
        bench.main([*common, "--jobs", "1", "--out", str(elsewhere), "--results", str(results)])
        == 0
    )
    assert "1 already done, 0 to train" in capsys.readouterr().out
    assert not (elsewhere / "SafetyToyBudget-v0" / "ppo_lag").exists()
    rows = table_rows((elsewhere / "SafetyToyBudget-v0" / "results.md").read_text())
    assert rows["ppo_lag"][:6] == table_rows(text)["ppo_lag"][:6]


PARK_ARGS = [
    "--tasks", "SafetyToyBudget-v0", "--algos", "ppo_lag", "--seeds", "0", "--steps", "600",
    "--num-envs", "2", "--set", "steps_per_epoch=200", "--set", "update_iters=1",
    "--set", "tensorboard=false", "--set", "keep_checkpoints=5", "--eval-episodes", "0",
    "--last-epochs", "1", "--jobs", "1", "--no-plot",
]  # fmt: skip


def stopped_after_epoch_1(whole: Path, out: Path) -> Path:
    """``out``'s copy of a finished 3-epoch run as a run stopped after epoch 1 leaves it."""
    run_dir = out / "SafetyToyBudget-v0" / "ppo_lag" / "seed0"
    shutil.copytree(whole / "SafetyToyBudget-v0" / "ppo_lag" / "seed0", run_dir)
    lines = (run_dir / "metrics.jsonl").read_text().splitlines(keepends=True)
    (run_dir / "metrics.jsonl").write_text(lines[0])
    for later in ("epoch_000002", "epoch_000003"):
        shutil.rmtree(run_dir / "checkpoints" / later)
    pointer = {"epoch": 1, "path": "epoch_000001"}
    (run_dir / "checkpoints" / "latest.json").write_text(json.dumps(pointer))
    return run_dir


def without_timing(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def test_a_parked_run_continues_on_another_machine(bench, tmp_path, capsys):
    """--park copies an unfinished run (newest checkpoint, metrics, run.json) into its record
    dir's resume/; a campaign with --results and an empty --out (a fresh clone elsewhere)
    continues it from there, with the metrics of a run never stopped, and the finished record
    replaces the parked run."""
    whole, results = tmp_path / "whole", tmp_path / "results"
    assert bench.main([*PARK_ARGS, "--out", str(whole)]) == 0
    stopped_after_epoch_1(whole, tmp_path / "here")
    park = [*PARK_ARGS, "--out", str(tmp_path / "here"), "--results", str(results), "--park"]
    assert bench.main(park) == 0
    record = results / "SafetyToyBudget-v0" / "ppo_lag" / "seed0"
    parked = record / "resume"
    assert sorted(p.relative_to(record).as_posix() for p in record.rglob("*") if p.is_file()) == [
        "resume/checkpoints/epoch_000001/state.json",
        "resume/checkpoints/epoch_000001/tensors.safetensors",
        "resume/checkpoints/latest.json",
        "resume/metrics.jsonl",
        "resume/run.json",
    ]
    assert [r["epoch"] for r in bench.read_records(parked)] == [1]
    # The records tree reports the parked run as unfinished (--include-partial shows it).
    assert bench.main([*PARK_ARGS, "--out", str(results), "--report-only"]) == 0
    assert "(no runs)" not in (record.parent.parent / "results.md").read_text()
    assert table_rows((record.parent.parent / "results.md").read_text())["ppo_lag"][1] == "—"
    report = [*PARK_ARGS, "--out", str(results), "--report-only", "--include-partial"]
    assert bench.main(report) == 0
    rows = table_rows((record.parent.parent / "results.md").read_text())
    assert rows["ppo_lag"][3] == "0/1 (+1 partial, ep. 1+)" and rows["ppo_lag"][1] != "—"
    capsys.readouterr()
    elsewhere = tmp_path / "elsewhere"
    assert bench.main([*PARK_ARGS, "--out", str(elsewhere), "--results", str(results)]) == 0
    assert "restored" in capsys.readouterr().out
    continued_dir = elsewhere / "SafetyToyBudget-v0" / "ppo_lag" / "seed0"
    assert "--resume true" in (continued_dir / "train.log").read_text()
    continued = bench.read_records(continued_dir)
    uninterrupted = bench.read_records(whole / "SafetyToyBudget-v0" / "ppo_lag" / "seed0")
    assert [r["epoch"] for r in continued] == [1, 2, 3]
    assert without_timing(continued) == without_timing(uninterrupted)
    assert not parked.exists() and (record / "policy.safetensors").is_file()
    assert without_timing(bench.read_records(record)) == without_timing(uninterrupted)


def test_a_stopped_campaign_parks_its_unfinished_runs(bench, tmp_path, monkeypatch):
    """Ctrl-C (or SIGTERM) in a campaign with --results parks what is unfinished, and a run
    dir that already holds a run is never overwritten by a parked one."""
    whole, results = tmp_path / "whole", tmp_path / "results"
    assert bench.main([*PARK_ARGS, "--out", str(whole)]) == 0
    run_dir = stopped_after_epoch_1(whole, tmp_path / "here")

    def interrupted(jobs, max_parallel, followups):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "run_jobs", interrupted)
    argv = [*PARK_ARGS, "--out", str(tmp_path / "here"), "--results", str(results)]
    assert bench.main(argv) == 130
    parked = results / "SafetyToyBudget-v0" / "ppo_lag" / "seed0" / "resume"
    assert bench.checkpoint_epoch(parked) == 1
    # The local run dir moves on (epoch 1 stays its newest here); restoring leaves it alone.
    before = (run_dir / "metrics.jsonl").read_bytes()
    assert bench.main(argv) == 130
    assert (run_dir / "metrics.jsonl").read_bytes() == before


def test_a_run_dir_with_no_checkpoint_gives_way_to_the_parked_run(bench, tmp_path, capsys):
    """A local run dir with metrics but no checkpoint (deleted, say) cannot resume, and
    ``acpo-train`` refuses to start over in it: the campaign moves it aside, kept whole, and
    continues the parked run in its place, to the metrics of a run never stopped."""
    whole, results = tmp_path / "whole", tmp_path / "results"
    assert bench.main([*PARK_ARGS, "--out", str(whole)]) == 0
    run_dir = stopped_after_epoch_1(whole, tmp_path / "here")
    park = [*PARK_ARGS, "--out", str(tmp_path / "here"), "--results", str(results), "--park"]
    assert bench.main(park) == 0
    shutil.rmtree(run_dir / "checkpoints")
    stale = (run_dir / "metrics.jsonl").read_bytes()
    capsys.readouterr()
    argv = [*PARK_ARGS, "--out", str(tmp_path / "here"), "--results", str(results)]
    assert bench.main(argv) == 0
    err = capsys.readouterr().err
    assert "no checkpoint to resume from" in err
    (aside,) = run_dir.parent.glob("seed0.unresumable-*")
    assert (aside / "metrics.jsonl").read_bytes() == stale
    uninterrupted = bench.read_records(whole / "SafetyToyBudget-v0" / "ppo_lag" / "seed0")
    assert without_timing(bench.read_records(run_dir)) == without_timing(uninterrupted)
    assert "--resume true" in (run_dir / "train.log").read_text()


def test_summary_figure_legends_every_panel_and_skips_unfinished_tasks(bench, tmp_path):
    """The legend lists an algorithm that only a later panel has (a run that is finished on
    one task only); a campaign with no finished run writes no figure (and does not fail)."""
    points = {
        "SafetyHalfCheetahVelocity-v1": [("acpo", 2900.0, 15.0, (2890.0, 2.6))],
        "SafetyPointGoal1-v0": [("acpo", 9.0, 11.0, None), ("ppo_lag", 20.0, 40.0, None)],
        "SafetyAntVelocity-v1": [],  # parked runs only
    }
    assert bench.legend_algorithms(points) == ["acpo", "ppo_lag"]
    assert bench.summary_figure(points, 25.0, tmp_path / "summary.png")
    assert (tmp_path / "summary.png").stat().st_size > 0
    assert not bench.summary_figure({"SafetyAntVelocity-v1": []}, 25.0, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_combined_table_marks_costs_over_the_limit_and_counts_acpo(bench):
    def run(ret, cost, finished=True):
        return bench.RunResult(
            seed=0,
            finished=finished,
            epochs=100 if finished else 40,
            eval_ret=ret,
            eval_cost=np.array([cost]),
            eval_ret_std=1.0,
            eval_cost_std=np.array([2.0]),
        )

    rows = {
        "SafetyHalfCheetahVelocity-v1": [
            bench.Row("acpo", "25", 1, [run(2000.0, 30.0)]),
            bench.Row("ppo_lag", "25", 1, [run(2500.0, 5.0)]),
        ],
        "SafetySwimmerVelocity-v1": [
            bench.Row("acpo", "25", 1, [run(50.0, 12.0)]),
            bench.Row("cpo", "25", 1, [run(40.0, 3.0, finished=False)]),  # still training
        ],
    }
    text = bench.combined_table(rows, 25.0, 12)
    lines = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in text.splitlines()}
    acpo_hc = lines[("SafetyHalfCheetahVelocity-v1", "acpo")]
    assert "**30.0 ± 2.0**" in acpo_hc and "3005 ± 6 / 5.14 ± 2.22" in acpo_hc
    assert "| 5.00 ± 2.00 | (not in the paper) |" in lines[("", "ppo_lag")]
    assert "| 12.0 ± 2.0 |" in lines[("SafetySwimmerVelocity-v1", "acpo")]
    assert ("", "cpo") not in lines  # not evaluated yet: no row
    assert text.endswith(
        "3 of the 12 cells are evaluated; ACPO's deterministic cost is within the limit (25) "
        "on 1 of the 2 tasks it has a cell on."
    )
