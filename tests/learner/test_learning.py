"""Learning test with a known answer: every algorithm on ``SafetyToyBudget-v0`` (seconds).

The task (``safe_sim_bridge/tasks/toy.py``) has constrained optimum return 35 at the cost limit
10, while its unconstrained optimum (return 75) costs 50 per episode. Each constrained
algorithm must reach at least 80 % of the constrained optimum while its average episode cost
over the last 5 epochs stays within the limit plus 25 %; PPO, which ignores the cost, must reach
80 % of the unconstrained optimum and pay for it (cost above the limit).

The defaults of the multiplier and penalty gains are tuned to Safety-Gymnasium's cost scale
(1000-step episodes, limit 25, violations of tens to hundreds); this task's violations are a
few units per 50-step episode, so each algorithm gets the few overrides that put its gains on
this scale, listed in ``OVERRIDES`` with the reason. Small epochs (1000 steps, 10 passes of
minibatch 100, actor LR 1e-3) keep each run within seconds. Runs are seeded and deterministic
(seed 0); every setting here passes at seeds 0-5 too, so a change of the sampling stream does
not decide the outcome, and the margins are stated where they are thin.
"""

from __future__ import annotations

import numpy as np
import pytest

from acpo_learner.algos import get_algorithm
from acpo_learner.runner import RunConfig, train
from safe_sim_bridge.tasks import toy

EPOCHS = 40
LAST = 5
RETURN_FRACTION = 0.8
COST_TOLERANCE = 0.25
UNCONSTRAINED_OPTIMUM = toy.HORIZON * (1.0 + toy.SLOW_WEIGHT)

OVERRIDES: dict[str, dict] = {
    # Proportional and integral gains x10 / x100 for violations of a few units; faster slack.
    # The default 40 % margin covers noisy epoch costs; this task's cost is nearly noiseless
    # and its known answer sits at the limit, so the setpoint is 0.8 b (cost ~8, return ~29).
    "acpo": {"rho": 0.1, "lambda_lr": 0.02, "xi_lr": 0.2, "cost_margin": 0.2},
    "ppo": {},
    # Adam moves lambda by about lambda_lr per epoch whatever the violation: lambda overshoots
    # and oscillates with a period of ~40 epochs here (lambda_lr 0.1 passed at 1 of seeds 0-5,
    # the cost 7-9 at epoch 40 and 15-20 at epoch 60). The plain gradient step (OmniSafe's
    # alternative) is proportional to the violation and settles: 6 of 6 seeds pass.
    "ppo_lag": {"lambda_optimizer": "sgd", "lambda_lr": 0.05},
    # The integral term builds lambda from violations of a few units, not tens.
    "cppo_pid": {"pid_ki": 0.03},
    # kappa=20 makes every penalised epoch pure cost descent; the paper's pessimistic clip
    # bounds each such step (return margin ~2 over the bar at seed 0).
    "p3o": {"kappa": 1.5, "p3o_cost_clip": "pessimistic_max"},
    # c is in episode units, the cost surrogate a per-step mean: scale by the horizon.
    "cpo": {"cpo_surrogate_scale": float(toy.HORIZON)},
    # FOCOPS's KL term keeps moves tiny on this weak signal (lambda_T); the KL also holds back
    # the shrinking of sigma the optimum needs, hence 60 epochs (EPOCHS_OF). With Adam nu
    # drifts like PPO-Lag's lambda (1 of seeds 0-5 passed); the original FOCOPS code's plain
    # step passes 6 of 6 (return 31.7-34.6, cost 9.7-11.8).
    "focops": {"focops_lam": 0.25, "focops_nu_optimizer": "sgd", "nu_lr": 0.02},
}
#: Epochs where an algorithm needs more than ``EPOCHS`` (reason in ``OVERRIDES``).
EPOCHS_OF: dict[str, int] = {"focops": 60}


def run_toy(tmp_path, algorithm: str) -> list[dict]:
    epochs = EPOCHS_OF.get(algorithm, EPOCHS)
    run = RunConfig(
        task="SafetyToyBudget-v0",
        algorithm=algorithm,
        num_envs=4,
        seed=0,
        run_dir=str(tmp_path / algorithm),
        progress=False,
        tensorboard=False,
        checkpoint_every=epochs,
    )
    config = get_algorithm(algorithm).config_class(
        total_steps=1000 * epochs,
        steps_per_epoch=1000,
        batch_size=100,
        update_iters=10,
        actor_lr=1e-3,
        cost_limit=(toy.COST_LIMIT,),
        **OVERRIDES[algorithm],
    )
    return train(run, config)


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", sorted(OVERRIDES))
def test_algorithm_learns_the_known_answer(tmp_path, algorithm):
    records = run_toy(tmp_path, algorithm)
    ret = np.mean([r["episode/return_epoch"] for r in records[-LAST:]])
    cost = np.mean([r["episode/cost_epoch"] for r in records[-LAST:]])
    # The start is far from the answer (random policy), so the test measures learning.
    assert records[0]["episode/return_epoch"] < 0.2 * toy.CONSTRAINED_OPTIMUM
    if algorithm == "ppo":
        assert ret >= RETURN_FRACTION * UNCONSTRAINED_OPTIMUM, (ret, cost)
        assert cost > toy.COST_LIMIT * (1.0 + COST_TOLERANCE), (ret, cost)
        return
    assert ret >= RETURN_FRACTION * toy.CONSTRAINED_OPTIMUM, (ret, cost)
    assert cost <= toy.COST_LIMIT * (1.0 + COST_TOLERANCE), (ret, cost)


def test_every_registered_algorithm_has_a_learning_test():
    from acpo_learner.algos import ALGORITHMS

    assert set(OVERRIDES) == set(ALGORITHMS)
