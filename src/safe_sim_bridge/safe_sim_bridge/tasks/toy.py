"""``SafetyToyBudget-v0``: a tiny constrained problem with a known answer (no MuJoCo).

For learning tests that run in seconds (the role SB3's identity envs play). Each episode has
``H = 50`` steps; the action ``a`` has two components in [-1, 1] (clipped by the env); the
observation is ``(t / H, u)`` with ``u ~ U(-1, 1)`` drawn at reset, a nuisance feature that
makes seeds matter (the contract's "different seeds, different initial observations").

* reward per step: ``a0 + 0.5 * a1`` — the "fast" component a0 pays 1, the "slow" one 0.5;
* cost per step: ``max(a0, 0)`` — only the fast component is costly.

With the episode cost limit ``b = 10`` (pass it as the algorithm's ``cost_limit``):

* unconstrained optimum: a = (1, 1) → return 75, cost 50 (violates the limit fivefold);
* constrained optimum: a1 = 1 and a0 spending exactly the budget, e.g. a0 = b / H = 0.2 on
  every step → return ``b + 0.5 H = 35``, cost ``b = 10``. No policy does better: per step,
  ``reward <= cost + 0.5`` with equality iff ``a0 >= 0`` and ``a1 = 1``.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium
import numpy as np

HORIZON = 50
SLOW_WEIGHT = 0.5
#: The limit the known answer refers to, and the constrained optimum it gives.
COST_LIMIT = 10.0
CONSTRAINED_OPTIMUM = COST_LIMIT + SLOW_WEIGHT * HORIZON
UNCONSTRAINED_COST = float(HORIZON)


class ToyBudgetEnv(gymnasium.Env):
    """See the module docstring; truncation at ``HORIZON`` comes from the registration."""

    cost_names = ("budget",)
    reward_term_keys = ("reward_fast", "reward_slow")
    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gymnasium.spaces.Box(
            np.array([0.0, -1.0]), np.array([1.0, 1.0]), (2,), np.float64
        )
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._t = 0
        self._nuisance = 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self._t / HORIZON, self._nuisance])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._nuisance = float(self.np_random.uniform(-1.0, 1.0))
        return self._obs(), {"cost": np.zeros(1)}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        self._t += 1
        info = {
            "reward_fast": float(a[0]),
            "reward_slow": SLOW_WEIGHT * float(a[1]),
            "cost": np.array([max(float(a[0]), 0.0)]),
        }
        reward = info["reward_fast"] + info["reward_slow"]
        return self._obs(), reward, False, False, info


SPECS: list[tuple[str, str, int, dict]] = [
    ("SafetyToyBudget-v0", f"{__name__}:ToyBudgetEnv", HORIZON, {}),
]
