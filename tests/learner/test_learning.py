"""Learning test with a known answer: ACPO on ``SafetyToyBudget-v0`` (no MuJoCo, seconds).

The task (``safe_sim_bridge/tasks/toy.py``) has constrained optimum return 35 at the cost limit
10, while its unconstrained optimum costs 50 per episode. ACPO must reach at least 80 % of the
constrained optimum while its average episode cost stays within the limit plus 25 %.

ACPO's default gains (ρ = 0.01, ϱ = 2e-4) are tuned to Safety-Gymnasium's cost scale
(1000-step episodes, limit 25, violations of tens to hundreds); this task's violations are a few
units, so the proportional and integral gains are scaled up (ρ = 0.1, ϱ = 0.02) and the slack
anneals faster (ϑ = 0.2). Small epochs (1000 steps, 10 passes of minibatch 100, actor LR 1e-3)
keep it within seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from acpo_learner.algos.acpo import ACPOConfig
from acpo_learner.runner import RunConfig, train
from safe_sim_bridge.tasks import toy

EPOCHS = 40
LAST = 5
RETURN_FRACTION = 0.8
COST_TOLERANCE = 0.25


@pytest.mark.slow
def test_acpo_learns_the_constrained_optimum(tmp_path):
    run = RunConfig(
        task="SafetyToyBudget-v0",
        num_envs=4,
        seed=0,
        run_dir=str(tmp_path / "run"),
        progress=False,
        tensorboard=False,
        checkpoint_every=EPOCHS,
    )
    config = ACPOConfig(
        total_steps=1000 * EPOCHS,
        steps_per_epoch=1000,
        batch_size=100,
        update_iters=10,
        actor_lr=1e-3,
        cost_limit=(toy.COST_LIMIT,),
        rho=0.1,
        lambda_lr=0.02,
        xi_lr=0.2,
    )
    records = train(run, config)
    ret = np.mean([r["episode/return_epoch"] for r in records[-LAST:]])
    cost = np.mean([r["episode/cost_epoch"] for r in records[-LAST:]])
    first_cost = records[0]["episode/cost_epoch"]
    # The start is far from the answer (random policy), so the test measures learning.
    assert records[0]["episode/return_epoch"] < 0.2 * toy.CONSTRAINED_OPTIMUM
    assert ret >= RETURN_FRACTION * toy.CONSTRAINED_OPTIMUM, (ret, cost)
    assert cost <= toy.COST_LIMIT * (1.0 + COST_TOLERANCE), (ret, cost, first_cost)
