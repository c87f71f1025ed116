"""With a constraint that never binds, the multiplier-based algorithms are PPO.

ACPO's cost weight is ``w = clip(λ + ρ L_c, 0, σ)``, CPPOPID's ``λ = max(0, K_p e + K_i Σe +
K_d Δe)`` and PPO-Lag's ``λ = max(0, λ + Adam step on (Ĵ_c − b))``; with a cost far below the
limit each is 0 from the first update on, and the actor step is PPO's clipped surrogate on
the reward advantage alone. On a task whose cost stays below the limit they must then train
the same actor, bit for bit, as PPO with the same actor LR schedule (ACPO's is constant by
default, the others decay it): the Table 1 campaign's Ant cells of CPPOPID and PPO-Lag (cost
~11 against the limit 25) are one and the same run for this reason, not a mix-up of records,
as was ACPO's while it decayed its LR too.
"""

from __future__ import annotations

import pytest
import torch

from acpo_learner.cli import train as train_cli
from acpo_learner.runner import load_algorithm, read_metrics


def _train(run_dir, algo: str, limit: float, **extra: str) -> tuple[dict, list[dict]]:
    flags = {
        "algo": algo,
        "task": "SafetyToyBudget-v0",
        "num-envs": 2,
        "steps-per-epoch": 200,
        "total-steps": 600,
        "update-iters": 2,
        "batch-size": 50,
        "cost-limit": limit,
        "progress": "false",
        "tensorboard": "false",
        "run-dir": run_dir,
        **extra,
    }
    assert train_cli.main([f"--{k}={v}" for k, v in flags.items()]) == 0
    algo_obj, _ = load_algorithm(run_dir)
    actor = {k: v.clone() for k, v in algo_obj.core.actor.state_dict().items()}
    return actor, read_metrics(run_dir)


@pytest.mark.parametrize("algo", ["acpo", "cppo_pid", "ppo_lag"])
def test_a_slack_constraint_trains_ppos_actor(tmp_path, algo):
    schedule = {"lr-decay": "false"} if algo == "acpo" else {}
    ppo, ppo_records = _train(tmp_path / "ppo", "ppo", 1e6, **schedule)
    other, records = _train(tmp_path / algo, algo, 1e6)
    assert records[-1]["episode/cost_epoch"] < 1e6
    for name, tensor in ppo.items():
        assert torch.equal(tensor, other[name]), name
    returns = [r["episode/return_epoch"] for r in records]
    assert returns == [r["episode/return_epoch"] for r in ppo_records]


def test_a_binding_constraint_does_not(tmp_path):
    """The same comparison with a limit the toy task's cost exceeds: the actors differ (so the
    test above can fail)."""
    ppo, _ = _train(tmp_path / "ppo", "ppo", 0.0, **{"lr-decay": "false"})
    acpo, _ = _train(tmp_path / "acpo", "acpo", 0.0)
    assert any(not torch.equal(t, acpo[k]) for k, t in ppo.items())
