"""NaN and infinities are refused in every numeric config field, by every entry path: the
dataclasses themselves, ``from_dict`` (run.json, checkpoints), ``acpo-train`` flags and ROS
parameters (``acpo_msgs_py.params``, the learner node's configure, a node process). Also: the
learner node's configure fails cleanly in a run directory another trainer holds."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from acpo_learner import config as config_lib
from acpo_learner.algos import ALGORITHMS
from acpo_learner.algos.acpo import ACPOConfig
from acpo_learner.cli import train as train_cli
from acpo_learner.config import ConfigError
from acpo_learner.runner import RunConfig
from acpo_msgs_py import params

BIN = Path(sys.executable).parent
BAD = (math.nan, math.inf, -math.inf)


def float_fields(cls: type) -> list[tuple[str, bool]]:
    """(name, is_tuple) of every float and tuple-of-float field of ``cls``."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if hint is float:
            out.append((f.name, False))
        elif typing.get_origin(hint) is tuple and typing.get_args(hint)[0] is float:
            out.append((f.name, True))
    return out


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
@pytest.mark.parametrize("bad", BAD, ids=["nan", "inf", "-inf"])
def test_every_float_field_of_every_algorithm_refuses_non_finite_values(algo, bad):
    cls = ALGORITHMS[algo].config_class
    fields = float_fields(cls)
    assert any(not t for _, t in fields) and any(t for _, t in fields)  # both kinds tested
    for name, is_tuple in fields:
        value = (1.0, bad) if is_tuple else bad
        with pytest.raises(ConfigError, match=rf"^{name}=.*not a finite number"):
            cls(**{name: value})
        # the same through from_dict (a run.json / checkpoint with NaN in it)
        values = config_lib.to_dict(cls())
        values[name] = list(value) if is_tuple else value
        with pytest.raises(ValueError, match=rf"^{name}=.*not a finite number"):
            config_lib.from_dict(cls, values)


def test_messages_name_the_field_and_the_value():
    with pytest.raises(ConfigError, match=r"^gamma=nan is not a finite number$"):
        ACPOConfig(gamma=math.nan)
    with pytest.raises(ConfigError, match=r"^cost_limit=\(10\.0, inf\): inf is not a finite"):
        ACPOConfig(cost_limit=(10.0, math.inf))
    # an unbounded field (no low/high) is checked too
    with pytest.raises(ConfigError, match=r"^lambda_max=inf is not a finite number$"):
        ACPOConfig(lambda_max=math.inf)
    ACPOConfig(gamma=1.0, cost_limit=(0.0, 1e300))  # finite extremes are fine


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--cost-limit", "nan"], "cost_limit=(nan,): nan is not a finite number"),
        (["--cost-limit", "10", "inf"], "cost_limit=(10.0, inf): inf is not a finite number"),
        (["--gamma", "nan"], "gamma=nan is not a finite number"),
        (["--actor-lr", "nan"], "actor_lr=nan is not a finite number"),
        (["--actor-lr", "inf"], "actor_lr=inf is not a finite number"),
        (["--rho", "nan"], "rho=nan is not a finite number"),
        (["--algo", "cpo", "--target-kl=-inf"], "target_kl=-inf is not a finite number"),
    ],
)
def test_cli_flags_refuse_non_finite_values(flags, message, tmp_path, capsys):
    with pytest.raises(ValueError) as error:
        train_cli.parse([*flags, "--run-dir", str(tmp_path)])
    assert str(error.value) == message
    assert train_cli.main([*flags, "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err == f"acpo-train: error: {message}\n"
    assert not (tmp_path / "run").exists()  # nothing written


def test_a_nan_metadata_value_in_a_checkpoint_config_is_refused():
    values = config_lib.to_dict(RunConfig())
    values["seed"] = math.nan  # an int field holding a float NaN (a hand-edited run.json)
    with pytest.raises(ConfigError, match=r"^seed=nan is not a finite number$"):
        config_lib.from_dict(RunConfig, values)


def test_ros_parameters_refuse_non_finite_values(context):
    # An array parameter has no ROS range: the read (the dataclass) refuses NaN.
    node = Node(
        "nan_array",
        context=context,
        parameter_overrides=[Parameter("cost_limit", value=[math.nan])],
    )
    try:
        params.declare(node, ACPOConfig)
        with pytest.raises(ValueError, match=r"^cost_limit=\(nan,\) is not a finite number$"):
            params.read(node, ACPOConfig)
    finally:
        node.destroy_node()
    # An unranged scalar: the read refuses it too.
    node = Node(
        "inf_scalar",
        context=context,
        parameter_overrides=[Parameter("lambda_max", value=math.inf)],
    )
    try:
        params.declare(node, ACPOConfig)
        with pytest.raises(ValueError, match=r"^lambda_max=inf is not a finite number$"):
            params.read(node, ACPOConfig)
    finally:
        node.destroy_node()
    # A ranged scalar: ROS itself refuses it when it is declared (NaN is in no range).
    node = Node(
        "nan_scalar", context=context, parameter_overrides=[Parameter("gamma", value=math.nan)]
    )
    try:
        with pytest.raises(InvalidParameterValueException, match=r"gamma out of range.*nan"):
            params.declare(node, ACPOConfig)
    finally:
        node.destroy_node()


def test_the_learner_node_does_not_configure_with_a_nan(tmp_path, context):
    from acpo_learner.nodes.learner_node import LearnerNode
    from acpo_msgs_py.run import bring_up

    learner = LearnerNode(
        namespace="/nan",
        context=context,
        parameter_overrides=[
            Parameter("task", value="SafetyToyBudget-v0"),
            Parameter("num_envs", value=2),
            Parameter("steps_per_epoch", value=200),
            Parameter("cost_limit", value=[math.nan]),
            Parameter("run_dir", value=str(tmp_path / "run")),
        ],
    )
    try:
        assert not bring_up(learner)  # configure refuses the NaN
        assert learner.session is None
        assert not (tmp_path / "run").exists()
    finally:
        learner.destroy_node()


def test_the_learner_node_does_not_configure_in_a_run_dir_in_use(tmp_path, context):
    from acpo_learner.nodes.learner_node import LearnerNode
    from acpo_learner.runner import RunDirLock
    from acpo_msgs_py.run import bring_up

    (tmp_path / "run").mkdir()
    held = RunDirLock(tmp_path / "run")  # another trainer
    try:
        learner = LearnerNode(
            namespace="/busy",
            context=context,
            parameter_overrides=[
                Parameter("task", value="SafetyToyBudget-v0"),
                Parameter("num_envs", value=2),
                Parameter("steps_per_epoch", value=200),
                Parameter("run_dir", value=str(tmp_path / "run")),
            ],
        )
        try:
            assert not bring_up(learner)  # configure refuses the locked run dir
            assert learner.session is None
            assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock"]
        finally:
            learner.destroy_node()
    finally:
        held.release()


@pytest.mark.parametrize(
    "parameter, message",
    [
        ("gamma:=.nan", "learner_node: error: Invalid parameter value (nan)"),
        ("gamma:=abc", "learner_node: error: Trying to set parameter 'gamma' to 'abc'"),
        ("cost_limit:=[.nan]", "configure failed: cost_limit=(nan,) is not a finite number"),
        ("algorithm:=nope", "unknown algorithm 'nope'"),
    ],
)
def test_a_learner_node_process_says_what_is_wrong_in_one_line(tmp_path, parameter, message):
    args = [
        str(BIN / "learner_node"),
        "--ros-args",
        "-r",
        "__ns:=/nan_proc",
        "-p",
        "task:=SafetyToyBudget-v0",
        "-p",
        f"run_dir:={tmp_path / 'run'}",
        "-p",
        parameter,
    ]
    env = {**os.environ, "ROS_LOG_DIR": str(tmp_path / "log")}
    result = subprocess.run(args, capture_output=True, text=True, timeout=120, env=env)
    output = result.stdout + result.stderr
    assert result.returncode in (1, 2), output
    assert "Traceback" not in output
    lines = [line for line in output.splitlines() if message in line]
    assert len(lines) == 1, output
    assert not (tmp_path / "run").exists()
