"""Sliding window of finished episodes: the episodic-cost estimate Ĵ_c (``algorithms.md`` §1.3).

Ĵ_c is the mean **undiscounted** episode cost over the last ``size`` finished episodes (50 by
default, as in OmniSafe 0.5.0); the window persists across epochs. Every constrained algorithm
reads its Ĵ_c from here, through the batch, never from a logger.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from acpo_learner.core.buffer import Episode


class EpisodeWindow:
    def __init__(self, size: int, num_costs: int) -> None:
        self.size, self.num_costs = size, num_costs
        self._episodes: deque[Episode] = deque(maxlen=size)

    def __len__(self) -> int:
        return len(self._episodes)

    def add(self, episode: Episode) -> None:
        self._episodes.append(episode)

    def mean_return(self) -> float:
        return float(np.mean([e.ret for e in self._episodes])) if self._episodes else 0.0

    def mean_cost(self) -> np.ndarray:
        """Mean undiscounted cost per constraint ``(K,)`` (zeros while the window is empty)."""
        if not self._episodes:
            return np.zeros(self.num_costs)
        return np.mean([e.cost for e in self._episodes], axis=0)

    def mean_length(self) -> float:
        return float(np.mean([e.length for e in self._episodes])) if self._episodes else 0.0

    def state_dict(self) -> dict:
        return {
            "episodes": [
                [e.ret, list(e.cost), list(e.discounted_cost), e.length] for e in self._episodes
            ]
        }

    def load_state_dict(self, state: dict) -> None:
        self._episodes.clear()
        for ret, cost, disc, length in state["episodes"]:
            self._episodes.append(Episode(float(ret), tuple(cost), tuple(disc), int(length)))
