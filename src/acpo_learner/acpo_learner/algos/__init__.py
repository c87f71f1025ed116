"""The algorithm registry: one plain dict, name -> class (each class names its config class)."""

from __future__ import annotations

from acpo_learner.algos.acpo import ACPO, ACPOConfig
from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.cpo import CPO, CPOConfig
from acpo_learner.algos.cppo_pid import CPPOPID, CPPOPIDConfig
from acpo_learner.algos.focops import FOCOPS, FOCOPSConfig
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.algos.p3o import P3O, P3OConfig
from acpo_learner.algos.ppo import PPO, PPOConfig
from acpo_learner.algos.ppo_lag import PPOLag, PPOLagConfig

ALGORITHMS: dict[str, type[Algorithm]] = {
    ACPO.name: ACPO,
    PPO.name: PPO,
    PPOLag.name: PPOLag,
    CPPOPID.name: CPPOPID,
    P3O.name: P3O,
    FOCOPS.name: FOCOPS,
    CPO.name: CPO,
}


def get_algorithm(name: str) -> type[Algorithm]:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {sorted(ALGORITHMS)}") from None


__all__ = [
    "ALGORITHMS",
    "ACPOConfig",
    "Algorithm",
    "CPOConfig",
    "CPPOPIDConfig",
    "FOCOPSConfig",
    "OnPolicyConfig",
    "P3OConfig",
    "PPOConfig",
    "PPOLagConfig",
    "get_algorithm",
]
