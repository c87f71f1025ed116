"""Running episode sums of a vector of environments: return, cost(s) and length (no ROS).

Where the steps are not kept, this is where an episode's totals are added up: by the lock-step
sim for its ``sim/episodes`` topic and by ``acpo-eval`` for the evaluation protocol. The
learner's rollout buffer keeps every step of its epoch and sums each finished episode's rows
(``acpo_learner.core.buffer``), which also gives the discounted cost; its sums are the ones
training reads (Ĵ_c, EpRet, EpCost). Both add the same float64 values; a running sum and a
sum over stored rows may differ in the last bits.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class EpisodeTotals(NamedTuple):
    """A finished episode of env ``env``: undiscounted return, cost per constraint, steps."""

    env: int
    ret: float
    cost: tuple[float, ...]
    length: int


class RunningEpisodes:
    """The running totals of ``num_envs`` environments' current episodes."""

    def __init__(self, num_envs: int, num_costs: int) -> None:
        self.ret = np.zeros(num_envs)
        self.cost = np.zeros((num_envs, num_costs))
        self.length = np.zeros(num_envs, np.int64)

    def reset(self) -> None:
        """Forget every episode in progress (every env was reset)."""
        self.ret[:], self.cost[:], self.length[:] = 0.0, 0.0, 0

    def step(self, reward: np.ndarray, cost: np.ndarray, done: np.ndarray) -> list[EpisodeTotals]:
        """Add one vector step (reward ``(N,)``, cost ``(N, K)``; ``done`` ``(N,)`` bool: the
        episode ended with this step); return the episodes it finished, by env index."""
        self.ret += reward
        self.cost += cost
        self.length += 1
        finished = [
            EpisodeTotals(
                int(i),
                float(self.ret[i]),
                tuple(float(c) for c in self.cost[i]),
                int(self.length[i]),
            )
            for i in np.flatnonzero(done)
        ]
        self.ret[done], self.length[done], self.cost[done] = 0.0, 0, 0.0
        return finished
