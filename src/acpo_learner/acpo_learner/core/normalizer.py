"""Running observation normalizer (``docs/algorithms.md`` §1.5).

Keeps the running mean and variance of raw observations with the parallel (Chan et al.) update,
so feeding a whole batch at once gives the same result as feeding it in pieces. Normalized
observations are ``clip((x - mean) / sqrt(var + eps), -clip, clip)``.

The statistics are frozen while an epoch is collected: the policy acts, and the learner trains,
on observations normalized with the statistics published with that policy; the epoch's raw
observations are folded in after the update (see
:class:`acpo_learner.algos.on_policy_core.OnPolicyCore`). This keeps the acting side (a ROS
executor) stateless and makes the ROS graph and the offline runner compute the same numbers.
"""

from __future__ import annotations

import numpy as np
import torch


class RunningNormalizer:
    """Mean/variance of a stream of vectors of shape ``(dim,)`` (float64 statistics)."""

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-8) -> None:
        self.dim, self.clip, self.eps = dim, clip, eps
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = 0

    def update(self, batch: np.ndarray) -> None:
        """Fold a batch of shape ``(..., dim)`` into the statistics."""
        x = np.asarray(batch, dtype=np.float64).reshape(-1, self.dim)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean = x.mean(axis=0)
        batch_var = x.var(axis=0)
        if self.count == 0:
            self.mean, self.var, self.count = batch_mean, batch_var, n
            return
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total

    def scale(self) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, 1/std)`` as float32, the two vectors a policy needs."""
        inv_std = 1.0 / np.sqrt(self.var + self.eps)
        return self.mean.astype(np.float32), inv_std.astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        mean, inv_std = self.scale()
        return np.clip((np.asarray(x, np.float32) - mean) * inv_std, -self.clip, self.clip)

    def normalize_torch(self, x: torch.Tensor) -> torch.Tensor:
        mean, inv_std = (torch.from_numpy(v) for v in self.scale())
        return torch.clamp((x - mean) * inv_std, -self.clip, self.clip)

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": int(self.count)}

    def load_state_dict(self, state: dict) -> None:
        mean, var = np.asarray(state["mean"], np.float64), np.asarray(state["var"], np.float64)
        if mean.shape != (self.dim,) or var.shape != (self.dim,):
            raise ValueError(f"normalizer state has shape {mean.shape}, expected ({self.dim},)")
        self.mean, self.var, self.count = mean, var, int(state["count"])
