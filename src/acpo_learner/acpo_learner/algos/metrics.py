"""Metric naming shared by the learner core and the algorithms."""

from __future__ import annotations


def suffix(k: int, num_costs: int) -> str:
    """Metric-name suffix of constraint ``k``: none for a single cost, ``/k`` otherwise."""
    return "" if num_costs == 1 else f"/{k}"
