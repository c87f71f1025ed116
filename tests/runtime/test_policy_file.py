"""The numpy runtime against the training policy, and the policy files it reads.

The training side (``Policy.act(obs, deterministic=True)`` then the env's ``scale_action``
with clipping) is the reference; the runtime must give the same actions to float tolerance,
from files written by ``acpo-export``, by ``bench/learning.py``'s ``export_record`` and by
the learner's policy messages, and refuse what it cannot act with.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from acpo_learner.cli import export
from acpo_learner.core.policy import POLICY_FORMAT, Policy
from acpo_learner.runner import load_algorithm, task_spec
from acpo_runtime import POLICY_FORMAT as RUNTIME_FORMAT
from acpo_runtime import PolicyFileError, RuntimePolicy
from safe_sim_bridge.vector import VectorEnv, scale_action

TASK, NUM_ENVS = "SafetyToyBudget-v0", 2  # of the trained_run fixture (conftest.py)
ROOT = Path(__file__).resolve().parents[2]
#: float32 network in both, the scaling in float64 in both: only the matrix-product kernels
#: (numpy's for a batch or a single row) may round differently.
TOL = {"rtol": 1e-5, "atol": 1e-6}


def metadata_of(path: Path) -> dict[str, str]:
    with safe_open(str(path), "np") as f:
        return dict(f.metadata())


def rollout_observations(task: str, seed: int, steps: int = 50) -> np.ndarray:
    """Observations the task really produces (random actions), plus far-out ones that the
    normalizer's clip must catch."""
    env = VectorEnv(task, NUM_ENVS, seed=seed)
    rng = np.random.default_rng(seed)
    try:
        obs, seen = env.reset_epoch(0), []
        for _ in range(steps):
            seen.append(obs.copy())
            obs = env.step(rng.uniform(-1, 1, (NUM_ENVS, env.act_dim))).obs
    finally:
        env.close()
    seen = np.concatenate(seen)
    extreme = rng.normal(0, 1e3, (20, seen.shape[1])).astype(np.float32)
    return np.concatenate([seen, extreme]).astype(np.float32)


def reference(policy: Policy, low, high, obs: np.ndarray) -> np.ndarray:
    """What training/evaluation sends to the env for ``obs``: the mean, scaled and clipped."""
    mean, _ = policy.act(obs, deterministic=True)
    return scale_action(mean, np.asarray(low), np.asarray(high))


# --------------------------------------------------------------------------------------------
# the same actions as the training policy


def test_exported_policy_acts_as_the_trained_one(trained_run: Path, exported: Path) -> None:
    """A real training run's policy: ``acpo-export`` -> RuntimePolicy gives the training
    policy's deterministic action, scaled and clipped as VectorEnv does, batch and row by
    row; the normalized observations agree too."""
    algo, meta = load_algorithm(trained_run)
    runtime = RuntimePolicy.load(exported)
    env = VectorEnv(TASK, 1, seed=0)
    try:
        low, high = env.action_low, env.action_high
        obs = rollout_observations(TASK, seed=11)
        mean, _ = algo.policy.act(obs, deterministic=True)
        expected = env.scale_action(mean)
    finally:
        env.close()
    assert (runtime.obs_dim, runtime.act_dim, runtime.hidden) == (
        algo.policy.obs_dim,
        algo.policy.act_dim,
        algo.policy.hidden,
    )
    np.testing.assert_array_equal(runtime.action_low, low)
    np.testing.assert_array_equal(runtime.action_high, high)
    assert not np.array_equal(algo.policy.obs_mean.numpy(), np.zeros(runtime.obs_dim))
    np.testing.assert_allclose(
        runtime.normalize(obs), algo.policy.normalize(torch.from_numpy(obs)).numpy(), **TOL
    )
    np.testing.assert_allclose(runtime.mean(obs), mean, **TOL)
    got = runtime.act(obs)
    assert got.shape == expected.shape and got.dtype == np.float64
    np.testing.assert_allclose(got, expected, **TOL)
    rows = np.stack([runtime.act(o) for o in obs])
    np.testing.assert_allclose(rows, expected, **TOL)
    assert runtime.metadata["epoch"] == str(meta["epoch"]) == "2"
    assert runtime.metadata["seed"] == "4"


def test_scaling_to_bounds_that_are_not_minus_one_one(tmp_path: Path) -> None:
    """Asymmetric bounds, and a mean far outside [-1, 1] (so that clipping happens): the
    runtime's affine map and clip are ``scale_action``'s."""
    torch.manual_seed(0)
    policy = Policy(5, 3, (8, 8), obs_clip=4.0)
    with torch.no_grad():
        policy.actor.mean_net.weights[-1].mul_(40.0)
    rng = np.random.default_rng(1)
    policy.set_normalizer(rng.normal(0, 2, 5), rng.uniform(0.2, 3.0, 5))
    low, high = np.array([-0.4, 0.0, -2.0]), np.array([0.4, 1.0, 3.0])
    tensors, metadata = policy.to_message_parts(7, task="custom", action_low=low, action_high=high)
    path = export.write_policy_file(tmp_path / "p.safetensors", tensors, metadata)
    runtime = RuntimePolicy.load(path)
    obs = rng.normal(0, 3, (200, 5)).astype(np.float32)
    expected = reference(policy, low, high, obs)
    np.testing.assert_allclose(runtime.act(obs), expected, **TOL)
    unclipped = scale_action(policy.act(obs, deterministic=True)[0], low, high, clip=False)
    assert ((unclipped < low) | (unclipped > high)).any(), "the test must exercise the clip"
    assert ((expected > low) & (expected < high)).any(), "... and the affine map"


def test_humanoid_sized_policy_with_the_task_bounds(tmp_path: Path) -> None:
    """The one velocity task whose bounds are not [-1, 1] (Humanoid, ±0.4): a policy file
    without bounds is exported again with the task's, and acts as the env would."""
    spec = task_spec("SafetyHumanoidVelocity-v1")
    bound = float(np.float32(0.4))  # the space's float32 bound, exactly
    assert set(spec.action_low) == {-bound} and set(spec.action_high) == {bound}
    policy = Policy(spec.obs_dim, spec.act_dim, (64, 64), obs_clip=10.0)
    tensors, metadata = policy.to_message_parts(0, task="SafetyHumanoidVelocity-v1")
    assert "action_low" not in metadata
    save_file(tensors, str(tmp_path / "old.safetensors"), metadata=metadata)
    assert export.main([str(tmp_path / "old.safetensors"), "--out", str(tmp_path / "new")]) == 0
    runtime = RuntimePolicy.load(tmp_path / "new")
    obs = np.random.default_rng(2).normal(0, 1, (64, spec.obs_dim)).astype(np.float32)
    np.testing.assert_allclose(
        runtime.act(obs), reference(policy, spec.action_low, spec.action_high, obs), **TOL
    )


# --------------------------------------------------------------------------------------------
# the files: acpo-export, bench/learning.py, policy messages


def test_acpo_export_writes_the_deployment_metadata(trained_run: Path, exported: Path) -> None:
    """Every metadata key the brief names, the run's checkpoint and a checkpoint directory give
    the same bytes (sorted metadata: reproducible), and the training side reads it back."""
    metadata = metadata_of(exported)
    assert metadata["format"] == POLICY_FORMAT == RUNTIME_FORMAT
    assert metadata["task"] == TASK and metadata["algorithm"] == "acpo"
    spec = task_spec(TASK)
    assert [float(v) for v in metadata["action_low"].split(",")] == list(spec.action_low)
    assert [float(v) for v in metadata["action_high"].split(",")] == list(spec.action_high)
    assert (metadata["obs_dim"], metadata["act_dim"], metadata["hidden"]) == ("2", "2", "64,64")
    assert float(metadata["obs_clip"]) > 0
    again = exported.with_name("again.safetensors")
    newest = trained_run / "checkpoints" / "epoch_000002"
    assert export.main([str(newest), "--out", str(again)]) == 0
    assert again.read_bytes() == exported.read_bytes()
    policy, seed = Policy.from_message_parts(load_file(str(exported)), metadata)
    assert seed == 4 and policy.hidden == (64, 64)


def test_export_record_of_bench_learning_is_a_runtime_policy_file(
    trained_run: Path, exported: Path, tmp_path: Path
) -> None:
    """``bench/learning.py``'s ``export_record`` writes the file acpo-export writes."""
    spec = importlib.util.spec_from_file_location("bench_learning_rt", ROOT / "bench/learning.py")
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # dataclasses look their module up while the class is built
    try:
        spec.loader.exec_module(bench)
        plan = bench.Plan(TASK, "acpo", 4, trained_run, 2, [], "10")
        record = bench.export_record(plan, SimpleNamespace(results=tmp_path / "results"))
    finally:
        sys.modules.pop(spec.name, None)
    path = record / bench.POLICY_FILE
    assert metadata_of(path) == metadata_of(exported)
    a, b = RuntimePolicy.load(path), RuntimePolicy.load(exported)
    obs = rollout_observations(TASK, seed=3, steps=5)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))


def test_a_policy_message_payload_loads_too(trained_run: Path) -> None:
    """What the learner publishes on learner/policy (to_message_parts with the task facts and
    the protocol's settings) is a runtime payload as well."""
    from acpo_msgs_py import codec

    algo, meta = load_algorithm(trained_run)
    tensors, metadata = export.policy_parts(algo, meta)
    metadata["run/task"] = TASK
    msg = codec.encode_policy(tensors, 2, metadata)
    runtime = RuntimePolicy.from_bytes(bytes(msg.data))
    obs = rollout_observations(TASK, seed=5, steps=5)
    np.testing.assert_allclose(
        runtime.act(obs), reference(algo.policy, runtime.action_low, runtime.action_high, obs)
    )


def test_older_metadata_still_loads_on_the_training_side_and_with_given_bounds(
    tmp_path: Path,
) -> None:
    """A file of before this format (no format, task, bounds): ``from_message_parts`` accepts
    it; the runtime needs the bounds and says how to get them; given bounds work; a file that
    carries its own refuses others; ``acpo-export`` without a task to take them from refuses."""
    policy = Policy(3, 2, (4,), obs_clip=5.0)
    tensors, metadata = policy.to_message_parts(1)
    old = {k: v for k, v in metadata.items() if k != "format"}
    Policy.from_message_parts(tensors, old)
    save_file(tensors, str(tmp_path / "old"), metadata=old)
    with pytest.raises(PolicyFileError, match=r"no action bounds.*acpo-export"):
        RuntimePolicy.load(tmp_path / "old")
    runtime = RuntimePolicy.load(tmp_path / "old", action_low=[-2, -2], action_high=[2, 2])
    obs = np.ones((1, 3), np.float32)
    np.testing.assert_allclose(runtime.act(obs), reference(policy, [-2, -2], [2, 2], obs), **TOL)
    tensors, metadata = policy.to_message_parts(1, action_low=[-1, -1], action_high=[1, 1])
    save_file(tensors, str(tmp_path / "new"), metadata=metadata)
    with pytest.raises(PolicyFileError, match="carries its own"):
        RuntimePolicy.load(tmp_path / "new", action_low=[-2, -2], action_high=[2, 2])
    assert export.main([str(tmp_path / "old"), "--out", str(tmp_path / "x")]) == 2


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda t, m: m.update(format="acpo-checkpoint/1"), "training checkpoint"),
        (lambda t, m: m.update(action_low="-1,-1,-1"), "3 and 2 values"),
        (lambda t, m: m.update(action_low="1,1", action_high="0,0"), "low <= high"),
        (lambda t, m: m.update(action_high="1,inf"), "finite"),
        (lambda t, m: m.update(action_high="1,x"), "comma-separated floats"),
        (lambda t, m: m.pop("obs_dim"), "lacks 'obs_dim'"),
        (lambda t, m: m.update(hidden="4,4"), "do not match"),
        (lambda t, m: t.update({"actor.extra": np.zeros(1, np.float32)}), "unexpected"),
        (lambda t, m: t.update(obs_mean=np.zeros(4, np.float32)), "expected F32 \\[3\\]"),
        (lambda t, m: t.update(obs_mean=np.zeros(3, np.float64)), "expected F32"),
        (lambda t, m: t["obs_inv_std"].__setitem__(0, np.nan), "NaN or infinite"),
        (lambda t, m: m.update(obs_clip="0"), "obs_clip"),
    ],
)
def test_the_runtime_refuses_what_it_cannot_act_with(tmp_path: Path, change, match) -> None:
    policy = Policy(3, 2, (4,), obs_clip=5.0)
    tensors, metadata = policy.to_message_parts(1, action_low=[-1, -1], action_high=[1, 1])
    tensors = {k: v.copy() for k, v in tensors.items()}
    change(tensors, metadata)
    save_file(tensors, str(tmp_path / "bad"), metadata=metadata)
    with pytest.raises(PolicyFileError, match=match):
        RuntimePolicy.load(tmp_path / "bad")


def test_truncated_and_foreign_files_are_refused(tmp_path: Path, exported: Path) -> None:
    data = exported.read_bytes()
    for name, payload in (("short", data[:5]), ("cut", data[:-8]), ("json", b"\x02" + b"\0" * 7)):
        (tmp_path / name).write_bytes(payload)
        with pytest.raises(PolicyFileError):
            RuntimePolicy.load(tmp_path / name)
    with pytest.raises(PolicyFileError, match="No such file"):
        RuntimePolicy.load(tmp_path / "missing")
    (tmp_path / "text").write_text("not a policy")
    assert export.main([str(tmp_path / "text"), "--out", str(tmp_path / "o")]) == 1


def test_training_side_validates_the_new_metadata() -> None:
    policy = Policy(3, 2, (4,), obs_clip=5.0)
    tensors, metadata = policy.to_message_parts(1, action_low=[-1, -1], action_high=[1, 1])
    for bad in ({"format": "other/1"}, {"action_high": "1"}, {"action_low": "2,2"}):
        with pytest.raises(ValueError):
            Policy.from_message_parts(tensors, {**metadata, **bad})
    with pytest.raises(ValueError, match="3 and 2 values"):
        policy.to_message_parts(1, action_low=[-1, -1, -1], action_high=[1, 1])


# --------------------------------------------------------------------------------------------
# no torch, no MuJoCo


def test_the_runtime_imports_neither_torch_nor_mujoco(exported: Path) -> None:
    """In a fresh interpreter: import the runtime and the node module, load a policy and act;
    neither torch nor MuJoCo (nor the training packages) get loaded."""
    code = textwrap.dedent(
        f"""
        import json
        import sys
        import numpy as np
        import acpo_runtime, acpo_runtime.policy, acpo_runtime.guard, acpo_runtime.deploy_node
        policy = acpo_runtime.RuntimePolicy.load({str(exported)!r})
        core = acpo_runtime.guard.DeployCore(policy, 0.1, "zeros")
        core.offer(np.zeros(policy.obs_dim), 0.0)
        assert core.tick(0.0).source == "policy"
        heavy = ("torch", "mujoco", "gymnasium", "acpo_learner", "safe_sim_bridge")
        print(json.dumps([m for m in heavy if m in sys.modules]))
        assert "rclpy" in sys.modules  # the node module did get imported
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
