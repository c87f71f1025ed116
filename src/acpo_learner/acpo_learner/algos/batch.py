"""What passes between the learner core and an algorithm's update: the epoch batch, the
per-epoch context, and the current policy evaluated on a (mini)batch."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """One epoch (or a minibatch of it) as flat tensors over M samples.

    obs (M, obs_dim) normalized; act (M, act_dim); logp_old (M,); adv_r (M,) standardized;
    adv_c (M, K) centered; target_v (M, 1+K) value targets (reward, then costs); mean_old
    (M, act_dim) and log_std_old (act_dim,) of the snapshot pi_old.
    """

    obs: torch.Tensor
    act: torch.Tensor
    logp_old: torch.Tensor
    adv_r: torch.Tensor
    adv_c: torch.Tensor
    target_v: torch.Tensor
    mean_old: torch.Tensor
    log_std_old: torch.Tensor

    @property
    def size(self) -> int:
        return self.obs.shape[0]

    def select(self, index: torch.Tensor | slice) -> Batch:
        """Rows ``index`` of every per-sample field (``log_std_old`` is shared)."""
        *per_sample, log_std_old = self
        return Batch(*(v[index] for v in per_sample), log_std_old)

    def minibatches(self, size: int) -> Iterator[Batch]:
        """Consecutive minibatches of ``size`` rows (the last one may be smaller): one split
        per field rather than one slice per field and minibatch."""
        *per_sample, log_std_old = self
        for rows in zip(*(v.split(size) for v in per_sample), strict=True):
            yield Batch(*rows, log_std_old)


@dataclass(frozen=True)
class EpochContext:
    """Per-epoch scalars an update needs, carried with the batch (never read from a logger).

    jc (K,): Ĵ_c from the episode window; jc_valid: False while no episode has finished (then
    multiplier updates are skipped, §1.3); limits (K,): the cost limits b.
    """

    jc: np.ndarray
    jc_valid: bool
    limits: np.ndarray


class PolicyEval(NamedTuple):
    """The current policy on a (mini)batch: ``logp`` and ``ratio`` (B,), ``mean`` (B, A),
    ``log_std`` (A,)."""

    logp: torch.Tensor
    ratio: torch.Tensor
    mean: torch.Tensor
    log_std: torch.Tensor
