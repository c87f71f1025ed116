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

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Transition:
    """One vector step of ``N`` environments (raw, un-normalized observations).

    obs (N, obs_dim); action (N, act_dim), the unscaled Gaussian sample; logp (N,), the
    behaviour policy's log-density of ``action``; reward (N,); cost (N, K); terminated,
    truncated (N,) bool; next_obs (N, obs_dim), the observation after the step, which is the
    true final observation where an episode ended.
    """

    obs: np.ndarray
    action: np.ndarray
    logp: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    next_obs: np.ndarray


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
        self.obs = np.zeros((*shape, obs_dim), np.float32)
        self.next_obs = np.zeros((*shape, obs_dim), np.float32)
        self.action = np.zeros((*shape, act_dim), np.float32)
        self.logp = np.zeros(shape, np.float32)
        self.reward = np.zeros(shape, np.float64)
        self.cost = np.zeros((*shape, num_costs), np.float64)
        self.terminated = np.zeros(shape, bool)
        self.truncated = np.zeros(shape, bool)
        self.clear()

    def clear(self) -> None:
        """Start a new epoch (episodes never span epochs: the envs are reset too)."""
        self.ptr = 0
        self._ep_ret = np.zeros(self.num_envs)
        self._ep_cost = np.zeros((self.num_envs, self.num_costs))
        self._ep_disc_cost = np.zeros((self.num_envs, self.num_costs))
        self._ep_len = np.zeros(self.num_envs, np.int64)
        self._ep_discount = np.ones((self.num_envs, 1))  # cost_gamma ** (episode step)

    @property
    def full(self) -> bool:
        return self.ptr == self.steps

    def add(self, step: Transition) -> list[Episode]:
        """Store one vector step; return the episodes that finished with it."""
        if self.full:
            raise RuntimeError("rollout buffer is full; call update() before adding more")
        t = self.ptr
        self.obs[t] = step.obs
        self.next_obs[t] = step.next_obs
        self.action[t] = step.action
        self.logp[t] = step.logp
        self.reward[t] = step.reward
        self.cost[t] = step.cost
        self.terminated[t] = step.terminated
        self.truncated[t] = step.truncated
        self.ptr += 1

        self._ep_ret += step.reward
        self._ep_cost += step.cost
        self._ep_disc_cost += self._ep_discount * step.cost
        self._ep_discount *= self.cost_gamma
        self._ep_len += 1
        done = step.terminated | step.truncated
        if not done.any():
            return []
        finished = []
        for i in np.flatnonzero(done):
            finished.append(
                Episode(
                    ret=float(self._ep_ret[i]),
                    cost=tuple(float(c) for c in self._ep_cost[i]),
                    discounted_cost=tuple(float(c) for c in self._ep_disc_cost[i]),
                    length=int(self._ep_len[i]),
                )
            )
            self._ep_ret[i] = 0.0
            self._ep_cost[i] = 0.0
            self._ep_disc_cost[i] = 0.0
            self._ep_discount[i] = 1.0
            self._ep_len[i] = 0
        return finished
