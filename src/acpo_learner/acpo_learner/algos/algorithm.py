"""The algorithm shell: the step-driven API (``docs/architecture.md`` §4), the same for every
algorithm: ``act(obs) -> (action, logp)``, ``record(transition)``, ``epoch_ready``,
``update() -> dict[str, float]``, ``state_dict()`` / ``load_state_dict()``. A subclass owns an
:class:`~acpo_learner.algos.on_policy_core.OnPolicyCore` (built here) and implements
``_update()``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.algos.on_policy_core import OnPolicyCore
from acpo_learner.core.buffer import Episode, Transition
from acpo_learner.core.policy import Policy


class Algorithm:
    """The step-driven shell shared by every algorithm; subclasses implement ``update()``.

    ``name`` is the registry key; ``config_class`` the algorithm's config dataclass.
    """

    name: str = ""
    config_class: type[OnPolicyConfig] = OnPolicyConfig
    #: False for single-constraint algorithms (CPO, FOCOPS): K > 1 is rejected.
    multi_constraint: bool = True
    #: False for algorithms that ignore the cost (PPO): the cost critics are not trained.
    uses_cost: bool = True

    def __init__(
        self,
        config: OnPolicyConfig,
        obs_dim: int,
        act_dim: int,
        num_envs: int,
        num_costs: int = 1,
        seed: int = 0,
    ) -> None:
        if not isinstance(config, self.config_class):
            raise TypeError(f"{self.name} needs a {self.config_class.__name__}")
        if num_costs < 1:
            raise ValueError("num_costs must be at least 1")
        if num_costs > 1 and not self.multi_constraint:
            raise ValueError(f"{self.name} supports a single constraint, got K={num_costs}")
        self.config = config
        self.seed = seed
        self.core = OnPolicyCore(
            config, obs_dim, act_dim, num_envs, num_costs, seed, self.uses_cost
        )

    @property
    def policy(self) -> Policy:
        return self.core.policy

    @property
    def epoch(self) -> int:
        return self.core.epoch

    @property
    def epoch_ready(self) -> bool:
        return self.core.epoch_ready

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.core.policy.act(obs, deterministic)

    def record(self, step: Transition) -> list[Episode]:
        return self.core.record(step)

    def record_block(self, block: Mapping[str, np.ndarray]) -> list[Episode]:
        """``T`` consecutive vector steps at once, ``{field: (T, N, ...)}`` (a learner node's
        epoch of chunks); the same as ``T`` calls of :meth:`record`."""
        return self.core.record_block(block)

    def update(self) -> dict[str, float]:
        """One epoch's update (the rollout must be complete), returns its statistics.

        Denormal floats are flushed to zero while it runs, on the calling thread (the learner
        node updates on its own thread). Without it, an update whose tensors drift into the
        denormal range (below ~1e-38: the critic's moments and gradients once the cost
        critic has fitted all-zero cost targets) ran 2.4x slower on this CPU
        (bench/RESULTS.md). The mode is switched off again afterwards, so the rollout (MuJoCo,
        numpy) computes the same numbers whichever thread or process it runs in.
        """
        torch.set_flush_denormal(True)
        try:
            start = time.perf_counter()
            stats = self._update()
        finally:
            torch.set_flush_denormal(False)
        stats["time/update"] = time.perf_counter() - start
        return stats

    def _update(self) -> dict[str, float]:
        raise NotImplementedError

    def algorithm_state(self) -> dict[str, Any]:
        """The algorithm's own state (multipliers, slack, …); empty by default."""
        return {}

    def load_algorithm_state(self, state: dict[str, Any]) -> None:
        del state

    def state_dict(self) -> dict[str, Any]:
        return {"core": self.core.state_dict(), "algorithm": self.algorithm_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.core.load_state_dict(state["core"])
        self.load_algorithm_state(state["algorithm"])
