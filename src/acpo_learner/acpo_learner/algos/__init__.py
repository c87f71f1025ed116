"""The algorithm registry: one plain dict, name -> class (each class names its config class)."""

from __future__ import annotations

from acpo_learner.algos.acpo import ACPO, ACPOConfig
from acpo_learner.algos.base import Algorithm, OnPolicyConfig

ALGORITHMS: dict[str, type[Algorithm]] = {
    ACPO.name: ACPO,
}


def get_algorithm(name: str) -> type[Algorithm]:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {sorted(ALGORITHMS)}") from None


__all__ = ["ALGORITHMS", "ACPOConfig", "Algorithm", "OnPolicyConfig", "get_algorithm"]
