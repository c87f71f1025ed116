"""The rollout schema: what one vector step of ``N`` environments records (imports no ROS).

Every part of the stack that holds transitions uses these names, in this order, with these
shapes: the offline runner's :class:`acpo_learner.core.buffer.Transition` and rollout buffer,
the lock-step sim's chunks (:class:`safe_sim_bridge.lockstep.Chunk`), the ``sim/transitions``
message (:func:`acpo_msgs_py.codec.encode_transitions`, whose field-list label is this order)
and the learner node, which files a sim's chunks and hands the epoch to the buffer as one block.

=============  =========================  =====================================================
field          shape                      meaning
=============  =========================  =====================================================
obs            ``(..., N, obs_dim)``      the observation acted on (raw, not normalized)
next_obs       ``(..., N, obs_dim)``      the observation after the step: the true final one
                                          where an episode ended (before the auto-reset)
action         ``(..., N, act_dim)``      the unscaled Gaussian sample
logp           ``(..., N)``               the behaviour policy's log-density of ``action``
reward         ``(..., N)``
cost           ``(..., N, K)``            one column per constraint
terminated     ``(..., N)`` bool          the episode really ended (bootstrap 0)
truncated      ``(..., N)`` bool          the time limit ended it (bootstrap from next_obs)
=============  =========================  =====================================================

``...`` is empty for one vector step and ``(T,)`` for ``T`` consecutive steps (a chunk).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

FIELDS = ("obs", "next_obs", "action", "logp", "reward", "cost", "terminated", "truncated")
#: The fields that are 0/1 flags (bool in memory, 0.0/1.0 in a message).
FLAGS = ("terminated", "truncated")
#: The fields that hold real numbers (must be finite).
VALUES = tuple(f for f in FIELDS if f not in FLAGS)
#: The fields with one value per env (no trailing axis).
SCALARS = ("logp", "reward", "terminated", "truncated")


@dataclass(frozen=True)
class TransitionSpec:
    """The widths of a task's transitions; ``None`` leaves a width open (a decoder that
    accepts any)."""

    obs_dim: int | None = None
    act_dim: int | None = None
    num_costs: int | None = None

    def width(self, name: str) -> int | None:
        """The last axis of ``name`` (1 for the per-env scalars, as a message stores them)."""
        return {
            "obs": self.obs_dim,
            "next_obs": self.obs_dim,
            "action": self.act_dim,
            "cost": self.num_costs,
        }.get(name, 1)

    def widths(self) -> list[tuple[str, int | None]]:
        """``(field, width)`` in :data:`FIELDS` order (a transition message's columns)."""
        return [(name, self.width(name)) for name in FIELDS]

    def shape(self, name: str, *lead: int) -> tuple[int | None, ...]:
        """The shape of ``name`` for the leading axes ``lead`` (``(N,)``, or ``(T, N)``)."""
        return tuple(lead) if name in SCALARS else (*lead, self.width(name))

    @functools.lru_cache(maxsize=8)  # noqa: B019  (a few specs live as long as the program)
    def shapes(self, *lead: int) -> tuple[tuple[str, tuple[int | None, ...]], ...]:
        """``(field, shape)`` for every field, in :data:`FIELDS` order."""
        return tuple((name, self.shape(name, *lead)) for name in FIELDS)

    def check_shapes(self, fields: Any, *lead: int) -> None:
        """Raise ``ValueError`` naming the first field of ``fields`` (attributes or a mapping)
        whose shape is not :meth:`shape` ``(name, *lead)``."""
        get = fields.__getitem__ if isinstance(fields, dict) else fields.__getattribute__
        for name, want in self.shapes(*lead):
            value = get(name)
            if getattr(value, "shape", None) != want and np.shape(value) != want:
                raise ValueError(
                    f"transition field {name!r} has shape {np.shape(value)}, not {want}"
                )
