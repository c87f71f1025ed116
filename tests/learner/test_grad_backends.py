"""The three ``grad_backend``s give the same whole update, for every algorithm.

``hand`` (closed-form gradients, eager), ``autograd`` (the reference losses through autograd,
eager) and ``compiled`` (the whole minibatch step through ``torch.compile``) each train the
same learner from the same seed for two epochs on the same data; every parameter, optimizer
moment, the algorithm's own state (multipliers, slack) and every statistic must agree to float
rounding. The compiled backend compiles once per algorithm here (a few seconds each).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from acpo_learner.algos import ALGORITHMS, get_algorithm, on_policy_core
from acpo_learner.algos.batch import Batch
from acpo_learner.algos.compiled import (
    BACKEND_ENV,
    STEPS_PER_CALL,
    minibatch_groups,
    resolve_backend,
)
from acpo_learner.runner import rollout_epoch
from safe_sim_bridge.vector import VectorEnv

TASK, NUM_ENVS = "SafetyToyBudget-v0", 2


@pytest.fixture(autouse=True)
def _two_steps_per_call(monkeypatch):
    """Groups of 2 minibatches per compiled call: the grouped program, compiled in about half
    the time of the default's 4 (the default has its own test below)."""
    monkeypatch.setattr(on_policy_core, "STEPS_PER_CALL", 2)


def _train(name: str, backend: str, epochs: int = 2, steps: int = 256, **overrides):
    """Two epochs of ``name`` on the toy task; the algorithm and each epoch's statistics."""
    env = VectorEnv(TASK, NUM_ENVS, seed=3)
    cls = get_algorithm(name)
    config = cls.config_class(
        steps_per_epoch=steps,  # 256: 4 full minibatches of 64, two compiled calls of 2
        total_steps=steps * epochs,
        grad_backend=backend,
        cost_limit=(1.0,),  # the constraint binds from the first epoch
        **{"update_iters": 2, **overrides},
    )
    algo = cls(config, env.obs_dim, env.act_dim, NUM_ENVS, env.num_costs, seed=5)
    records = []
    for _ in range(epochs):
        rollout_epoch(algo, env)
        stats = algo.update()
        records.append({k: v for k, v in stats.items() if not k.startswith("time/")})
    env.close()
    return algo, records


def _flat_state(algo) -> dict[str, np.ndarray]:
    """Every tensor of the learner (networks, optimizer moments) and its algorithm state."""
    core = algo.core
    out = {"actor": core.actor_flat.numpy().copy(), "critics": core.critic_flat.numpy().copy()}
    for name, opt in (("actor_opt", core.actor_optimizer), ("critic_opt", core.critic_optimizer)):
        out[f"{name}/m"] = opt.exp_avg[0].numpy().copy()
        out[f"{name}/v"] = opt.exp_avg_sq[0].numpy().copy()
        out[f"{name}/step"] = np.array([opt.step_count])
    for key, value in _leaves(algo.algorithm_state(), "algo"):
        out[key] = np.asarray(value, dtype=np.float64)
    return out


def _leaves(tree, prefix):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, f"{prefix}/{k}")
    elif isinstance(tree, bool | int | float | list | tuple | np.ndarray):
        yield prefix, tree


def _assert_same_run(a, b, rtol: float, atol: float) -> None:
    (algo_a, rec_a), (algo_b, rec_b) = a, b
    state_a, state_b = _flat_state(algo_a), _flat_state(algo_b)
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        np.testing.assert_allclose(state_b[key], state_a[key], rtol=rtol, atol=atol, err_msg=key)
    for epoch, (ra, rb) in enumerate(zip(rec_a, rec_b, strict=True)):
        assert ra.keys() == rb.keys(), f"epoch {epoch}: different statistics"
        for key in ra:
            np.testing.assert_allclose(
                rb[key], ra[key], rtol=rtol, atol=atol, err_msg=f"epoch {epoch} {key}"
            )


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_autograd_backend_gives_the_hand_update(name):
    _assert_same_run(_train(name, "hand"), _train(name, "autograd"), rtol=2e-4, atol=2e-5)


def _compiled(name: str, **overrides):
    """:func:`_train` on the compiled backend, which must not have fallen back to ``hand``
    (a fallback would make the comparison trivially true)."""
    run = _train(name, "compiled", **overrides)
    assert run[0].core.grad_backend == "compiled", "the compiled step fell back to hand"
    return run


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_compiled_backend_gives_the_hand_update(name):
    _assert_same_run(_train(name, "hand"), _compiled(name), rtol=2e-4, atol=2e-5)


@pytest.mark.parametrize(
    "overrides",
    [
        {"policy_slack": "fixed", "entropy_coef": 0.01, "xi_lr": 0.1},  # the ADMM square
        {"policy_slack": "exact", "sigma_max": 0.05},  # w at the cap σ
        {"sigma_hold_epochs": 0},  # σ changes every epoch: no recompilation
        {"sigma_schedule": "constant"},  # σ ≡ σ_max
    ],
)
def test_compiled_acpo_variants(overrides):
    """Options that change the loss's shape: both slack forms, the cap, the entropy bonus."""
    hand = _train("acpo", "hand", **overrides)
    _assert_same_run(hand, _compiled("acpo", **overrides), rtol=2e-4, atol=2e-5)


def test_focops_omnisafe_mask_on_every_backend():
    """OmniSafe's broadcast FOCOPS loss: hand, autograd and compiled give the same update."""
    hand = _train("focops", "hand", focops_mask="omnisafe")
    _assert_same_run(hand, _train("focops", "autograd", focops_mask="omnisafe"), 2e-4, 2e-5)
    _assert_same_run(hand, _compiled("focops", focops_mask="omnisafe"), rtol=2e-4, atol=2e-5)


@pytest.mark.parametrize("name", ["ppo_lag", "cpo"])
def test_the_default_group_and_the_minibatches_left_over(name, monkeypatch):
    """The default steps per call, on an epoch of 5 full minibatches and a short one: a group
    of 4 compiled, then the fifth and the short one eagerly (one program, not three). CPO's
    critics regress without an actor step."""
    monkeypatch.setattr(on_policy_core, "STEPS_PER_CALL", STEPS_PER_CALL)
    assert STEPS_PER_CALL == 4
    bs = get_algorithm(name).config_class().batch_size  # CPO's critics: 128
    hand = _train(name, "hand", steps=5 * bs + 32)
    compiled = _compiled(name, steps=5 * bs + 32)
    _assert_same_run(hand, compiled, rtol=2e-4, atol=2e-5)
    (step,) = compiled[0].core._compiled.values()
    assert step.verified == {(4, bs)}  # the leftovers compiled nothing


def test_minibatch_groups_keep_the_order_and_the_sizes():
    rows = [4, 4, 4, 4, 4, 2]
    batch = Batch(*(torch.arange(sum(rows)).float() for _ in range(7)), torch.zeros(1))
    minibatches = list(batch.minibatches(4))
    groups = list(minibatch_groups(iter(minibatches), 2))
    assert [[mb.size for mb in g] for g in groups] == [[4, 4], [4, 4], [4], [2]]
    flat = [mb for g in groups for mb in g]
    assert all(a is b for a, b in zip(flat, minibatches, strict=True))
    assert [len(g) for g in minibatch_groups(iter(minibatches), 4)] == [4, 1, 1]
    assert [len(g) for g in minibatch_groups(iter(minibatches), 1)] == [1] * 6
    assert [len(g) for g in minibatch_groups(iter(minibatches[:5]), 5)] == [5]


def test_a_failed_compilation_falls_back_to_the_hand_backend(monkeypatch, caplog):
    """No C++ toolchain (or any compiler error): one warning, then exactly the hand run."""

    def broken_compile(fn, **kwargs):
        def run(*args):
            raise RuntimeError("no compiler here")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    with caplog.at_level(logging.WARNING, logger="acpo_learner"):
        fallback = _train("ppo_lag", "compiled")
    assert "using grad_backend=hand" in caplog.text
    assert fallback[0].core.grad_backend == "hand"
    _assert_same_run(_train("ppo_lag", "hand"), fallback, rtol=0.0, atol=0.0)


def test_auto_resolves_from_the_environment(monkeypatch):
    monkeypatch.setenv(BACKEND_ENV, "autograd")
    assert resolve_backend("auto") == "autograd"
    assert resolve_backend("hand") == "hand"
    monkeypatch.delenv(BACKEND_ENV)
    assert resolve_backend("auto") == "compiled"
    monkeypatch.setenv(BACKEND_ENV, "fastest")
    with pytest.raises(ValueError, match=BACKEND_ENV):
        resolve_backend("auto")


_COMPILE_ONCE = """
import sys
sys.path.insert(0, {tests!r})
from test_grad_backends import _train
run = _train("ppo", "compiled", epochs=1)
print("backend", run[0].core.grad_backend)
"""


def test_a_damaged_library_in_the_inductor_cache_is_compiled_again(tmp_path):
    """Two processes compiling the same program at once can leave a truncated ``.so`` in the
    shared inductor cache (seen here: "file too short"); a later process must not fall back
    to ``hand`` for good because of it, but remove the library and compile again."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    script = _COMPILE_ONCE.format(tests=str(Path(__file__).parent))

    def compile_once() -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
        )

    first = compile_once()
    assert "backend compiled" in first.stdout, first.stderr[-2000:]
    libraries = list((tmp_path / "inductor").rglob("*.main.so"))  # the compiled programs
    assert libraries, "the compile left no program library in the cache"
    for library in libraries:  # what a killed or racing writer leaves behind
        library.write_bytes(library.read_bytes()[:64])
    second = compile_once()
    assert "backend compiled" in second.stdout, second.stderr[-2000:]
    assert "damaged library" in second.stderr


_HAND_IMPORTS = """
import sys
sys.path.insert(0, {tests!r})
from test_grad_backends import _train
for name in ("ppo_lag", "acpo", "cpo"):
    _train(name, "hand", epochs=1)
print("dynamo imported:", "torch._dynamo" in sys.modules)
"""


def test_the_hand_backend_never_imports_the_compiler():
    """torch._dynamo (and sympy, inductor, ...) costs ~120 MB of resident memory; an update
    without a compiled step must not import it (``torch.compiler.set_stance``, which an
    earlier build entered around every pass, does)."""
    import subprocess
    import sys
    from pathlib import Path

    script = _HAND_IMPORTS.format(tests=str(Path(__file__).parent))
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert "dynamo imported: False" in done.stdout, done.stderr[-2000:]


def test_python_signal_handlers_may_run_during_compiled_steps():
    """A Python-level signal handler (acpo-train's SIGTERM handler, a user's SIGALRM) runs in
    the main thread between bytecodes, also inside a compiled call, where dynamo sees its frame
    as one more to look up. With guard evaluation skipped after the first pass (an earlier
    build) that lookup was a forbidden recompilation: the update died with a RuntimeError and a
    traceback. Here a handler fires every 0.2 ms through three passes of compiled steps."""
    import signal

    calls = []
    previous = signal.signal(signal.SIGALRM, lambda signum, frame: calls.append(signum))
    signal.setitimer(signal.ITIMER_REAL, 0.0002, 0.0002)
    try:
        algo, records = _train(
            "ppo_lag", "compiled", epochs=2, steps=4096, update_iters=3, kl_early_stop=False
        )
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)
    assert algo.core.grad_backend == "compiled"
    assert [r["policy/passes"] for r in records] == [3.0, 3.0]
    assert len(calls) > 100


def test_the_compiled_step_skips_dynamos_guard_profile(monkeypatch):
    """torch 2.13 times every new program's guards after writing a buffer of the last-level
    cache's size (32 MB on a 32 MiB L3: the process's peak RSS). The compiled step builds
    and checks its guards without that profile; the function is put back afterwards."""
    import torch._dynamo.guards as guards

    calls = []

    def counting(*args):
        calls.append(args)
        return 0.0

    monkeypatch.setattr(guards, "profile_guard_manager", counting)
    torch._dynamo.reset()
    torch.compile(lambda x: x * 2.0 + 1.0, fullgraph=True)(torch.ones(3))
    assert calls, "torch no longer profiles its guards here: the workaround can go"
    calls.clear()
    _compiled("ppo_lag", epochs=1)
    assert calls == []
    assert guards.profile_guard_manager is counting
