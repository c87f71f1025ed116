"""bench/vs_omnisafe.py: our side's ``--set`` values (typed per algorithm, checked up front)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def vs():
    path = ROOT / "bench" / "vs_omnisafe.py"
    spec = importlib.util.spec_from_file_location("bench_vs_omnisafe", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def test_set_values_are_typed_for_the_algorithm_that_has_them(vs):
    items = ["focops_mask=omnisafe", "focops-lam=2"]
    assert vs.ours_overrides(items, "focops") == {"focops_mask": "omnisafe", "focops_lam": 2.0}
    assert vs.ours_overrides([], "cpo") == {}


def test_set_rejects_keys_no_algorithm_has_and_run_settings(vs):
    with pytest.raises(ValueError, match="no selected algorithm"):
        vs.ours_overrides(["focops_mask=omnisafe"], "cpo")
    with pytest.raises(SystemExit):  # the parent checks before the first run
        vs.main(["--omnisafe-python", "python", "--algos", "cpo", "--set", "focops_mask=x"])


def test_child_command_carries_the_set_values(vs):
    args = vs.argparse.Namespace(
        epochs=2, steps_per_epoch=20_000, no_kl_stop=False, set=["focops_mask=omnisafe"]
    )
    cmd = vs.ours_cmd(args, "focops", "SafetyPointGoal1-v0")
    assert cmd[cmd.index("--set") + 1] == "focops_mask=omnisafe"


def test_a_child_gets_only_the_set_values_its_algorithm_has(vs):
    """``--algos focops cpo --set focops_mask=omnisafe``: CPO's child must not be given a key
    its config lacks (it would refuse it and fail the whole benchmark)."""
    args = vs.argparse.Namespace(
        epochs=2, steps_per_epoch=20_000, no_kl_stop=False, set=["focops_mask=omnisafe"]
    )
    assert "--set" not in vs.ours_cmd(args, "cpo", "SafetyPointGoal1-v0")
    assert vs.items_for(["focops_mask=omnisafe", "gamma=0.9"], "cpo") == ["gamma=0.9"]
