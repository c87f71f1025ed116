"""Rollout storage, finished-episode bookkeeping and GAE (``docs/algorithms.md`` §1.2).

``terminated`` and ``truncated`` stay apart from the simulator to :func:`gae`, the one place
where they are used:

* ``terminated``: the episode really ended; bootstrap 0;
* ``truncated`` (time limit): bootstrap from the value of the **true final observation**, which
  every step carries as ``next_obs`` (before the vector env's auto-reset);
* end of the epoch cuts the segment: the last step bootstraps from ``V(next_obs)`` too.

Either flag stops the advantage recursion at that step.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from acpo_msgs_py.transition import FLAGS, VALUES

BOOL = np.dtype(bool)


@dataclass(frozen=True)
class Transition:
    """One vector step of ``N`` environments, the fields of ``acpo_msgs_py.transition`` in its
    order: obs (N, obs_dim), raw; next_obs (N, obs_dim), the true final observation where an
    episode ended; action (N, act_dim), the unscaled Gaussian sample; logp (N,), the behaviour
    policy's log-density of ``action``; reward (N,); cost (N, K); terminated, truncated (N,)
    bool.
    """

    obs: np.ndarray
    next_obs: np.ndarray
    action: np.ndarray
    logp: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    @classmethod
    def of_step(cls, obs: np.ndarray, action: np.ndarray, logp: np.ndarray, out) -> Transition:
        """The transition of acting with ``action`` (log-density ``logp``) in ``obs``, where
        ``out`` is the vector env's step result (``reward``, ``cost``, ``terminated``,
        ``truncated``, ``next_obs``)."""
        return cls(
            obs=obs,
            next_obs=out.next_obs,
            action=action,
            logp=logp,
            reward=out.reward,
            cost=out.cost,
            terminated=out.terminated,
            truncated=out.truncated,
        )


@dataclass(frozen=True)
class Episode:
    """A finished episode: undiscounted return and cost(s) (K,), discounted cost(s), length."""

    ret: float
    cost: tuple[float, ...]
    discounted_cost: tuple[float, ...]
    length: int


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: np.ndarray | float,
    lam: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over a ``(T, N, ...)`` rollout.

    ``rewards``, ``values`` (V(s_t)) and ``next_values`` (V(next_obs_t)) share a shape
    ``(T, N, C)`` for ``C`` signals (reward and costs); ``terminated``/``truncated`` are
    ``(T, N)``; ``gamma``/``lam`` broadcast against ``(C,)``. Returns ``(advantages,
    value_targets)`` with targets = advantages + values (the GAE-λ return).
    """
    not_terminated = (~terminated.astype(bool))[..., None]
    not_done = (~(terminated.astype(bool) | truncated.astype(bool)))[..., None]
    deltas = rewards + gamma * not_terminated * next_values - values
    decay = gamma * lam * not_done
    advantages = np.zeros_like(deltas)
    running = np.zeros_like(deltas[0])
    for t in range(deltas.shape[0] - 1, -1, -1):
        running = deltas[t] + decay[t] * running
        advantages[t] = running
    return advantages, advantages + values


class RolloutBuffer:
    """Fixed-size storage of one epoch, ``steps`` vector steps of ``num_envs`` environments.

    Also follows every environment's running episode so that finished episodes (and only those,
    §1.2.3) are reported with raw undiscounted return/cost and the discounted cost.

    A step's float fields live side by side in two row arrays: ``obs``, ``next_obs``,
    ``action`` and ``logp`` in one float32 array, ``reward`` and ``cost`` in one float64 array
    (``signals``, the order GAE takes them in), so that checking a step for non-finite values
    is two calls, not six; the named fields are views into them. At ``N = 1`` the per-step
    overhead of acting and recording is as large as the simulator step itself
    (``bench/RESULTS.md``).
    """

    def __init__(
        self,
        steps: int,
        num_envs: int,
        obs_dim: int,
        act_dim: int,
        num_costs: int,
        cost_gamma: float,
    ) -> None:
        self.steps, self.num_envs, self.num_costs = steps, num_envs, num_costs
        self.cost_gamma = cost_gamma
        shape = (steps, num_envs)
        o, a = obs_dim, act_dim
        self.rows = np.zeros((*shape, 2 * o + a + 1), np.float32)
        self.obs = self.rows[..., :o]
        self.next_obs = self.rows[..., o : 2 * o]
        self.action = self.rows[..., 2 * o : 2 * o + a]
        self.logp = self.rows[..., 2 * o + a]
        self.signals = np.zeros((*shape, 1 + num_costs), np.float64)
        self.reward = self.signals[..., 0]
        self.cost = self.signals[..., 1:]
        self.terminated = np.zeros(shape, bool)
        self.truncated = np.zeros(shape, bool)
        self._cost_discount = cost_gamma ** np.arange(steps)[:, None]
        self.clear()

    def clear(self) -> None:
        """Start a new epoch (episodes never span epochs: the envs are reset too)."""
        self.ptr = 0
        self._ep_start = np.zeros(self.num_envs, np.int64)  # the row each episode began at

    @property
    def full(self) -> bool:
        return self.ptr == self.steps

    def add(self, step: Transition) -> list[Episode]:
        """Store one vector step; return the episodes that finished with it.

        Raises ``ValueError`` if a float field (or a flag given as numbers) is not finite,
        including a value beyond float32's range in a field stored as float32; the step is not
        stored (its row, beyond the pointer, is overwritten by the next step).
        """
        if self.full:
            raise RuntimeError("rollout buffer is full; call update() before adding more")
        t = self.ptr
        self._store(t, step.__getattribute__)
        self.ptr += 1
        return self._finished(t, t + 1)

    def add_block(self, block: Mapping[str, np.ndarray]) -> list[Episode]:
        """Store ``T`` consecutive vector steps at once (every field ``(T, N, ...)``, e.g. a
        learner node's epoch of chunks); return the episodes that finished in them, in the
        order :meth:`add` step by step would (by step, then env). All or nothing: a non-finite
        value stores none of them (``ValueError``, as :meth:`add`)."""
        if self.full:
            raise RuntimeError("rollout buffer is full; call update() before adding more")
        t0, steps = self.ptr, len(block["obs"])
        if t0 + steps > self.steps:
            raise RuntimeError(
                f"rollout buffer holds {self.steps - t0} more steps, not {steps}; call update()"
            )
        self._store(slice(t0, t0 + steps), block.__getitem__)
        self.ptr += steps
        return self._finished(t0, t0 + steps)

    def _store(self, rows: int | slice, get: Callable[[str], np.ndarray]) -> None:
        """Write the fields ``get(name)`` at ``rows`` (one index, or a slice for a block) and
        check them; on ``ValueError`` nothing counts as stored (the pointer is not moved)."""
        for name in VALUES:
            getattr(self, name)[rows] = get(name)
        if not (np.isfinite(self.rows[rows]).all() and np.isfinite(self.signals[rows]).all()):
            for name in VALUES:
                if not np.isfinite(getattr(self, name)[rows]).all():
                    raise ValueError(f"transition field {name!r} has non-finite values")
        for name in FLAGS:
            flags = get(name)
            if getattr(flags, "dtype", None) != BOOL and not np.isfinite(flags).all():
                raise ValueError(f"transition field {name!r} has non-finite values")
        self.terminated[rows] = get("terminated")
        self.truncated[rows] = get("truncated")

    def _finished(self, t0: int, t1: int) -> list[Episode]:
        """The episodes that ended in rows ``t0 .. t1 - 1``, by step, then env."""
        done = self.terminated[t0:t1] | self.truncated[t0:t1]
        if not done.any():
            return []
        finished = []
        for dt, i in np.argwhere(done):
            t = t0 + int(dt)
            start = int(self._ep_start[i])
            reward = self.reward[start : t + 1, i]
            cost = self.cost[start : t + 1, i]
            finished.append(
                Episode(
                    ret=float(reward.sum()),
                    cost=tuple(float(c) for c in cost.sum(axis=0)),
                    discounted_cost=tuple(
                        float(c) for c in (self._cost_discount[: t + 1 - start] * cost).sum(axis=0)
                    ),
                    length=t + 1 - start,
                )
            )
            self._ep_start[i] = t + 1
        return finished
