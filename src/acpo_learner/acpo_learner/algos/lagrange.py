"""Cost multipliers shared by the Lagrangian baselines (``docs/algorithms.md`` §3, §4, §6).

Two small standalone controllers over K independent constraints, fed once per epoch with the
violation e = Ĵ_c − b (K,) and holding plain-float state (their ``state_dict()`` goes into the
checkpoint JSON):

* :class:`Lagrange`: gradient ascent on the Lagrangian, i.e. one optimizer step on the loss
  ℓ(λ) = −λ·e followed by the projection λ ∈ [0, upper]. ``optimizer="adam"`` is OmniSafe's
  choice (PPO-Lag, FOCOPS): a scalar Adam normalizes its step, so λ moves by about ``lr`` per
  epoch whatever the violation (SafePO issue #69). ``optimizer="sgd"`` is the plain
  λ ← λ + lr·e of the original FOCOPS/CUP code.
* :class:`PIDLagrange`: the positional PID-Lagrangian of Stooke, Achiam & Abbeel (2020),
  "Responsive Safety in Reinforcement Learning by PID Lagrangian Methods", OmniSafe variant
  (algorithms.md §4): λ = max(0, K_p P + I + K_d D) with an EMA-filtered error P, a
  non-negative integral I and a one-sided derivative D of the EMA cost level over
  ``d_delay`` updates.

:func:`combined_advantage` is the (1 + λ)-normalised advantage the Lagrangian actors share.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
import torch


class Lagrange:
    """K multipliers λ ≥ 0 updated by gradient ascent on −λ·(Ĵ_c − b) (algorithms.md §3).

    The Adam arithmetic is ``torch.optim.Adam``'s on each λ_k independently (same betas, eps
    and bias correction), so it reproduces OmniSafe's ``nn.Parameter`` multiplier exactly;
    the Adam moments are kept across the projection, as there.
    """

    OPTIMIZERS = ("adam", "sgd")

    def __init__(
        self,
        num_constraints: int,
        init: float,
        lr: float,
        optimizer: str = "adam",
        upper: float = math.inf,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if optimizer not in self.OPTIMIZERS:
            raise ValueError(f"optimizer={optimizer!r} is not one of {self.OPTIMIZERS}")
        if num_constraints < 1:
            raise ValueError("num_constraints must be at least 1")
        if not 0.0 <= init <= upper:
            raise ValueError(f"init={init} is outside [0, {upper}]")
        self.optimizer, self.lr, self.upper = optimizer, lr, upper
        self.betas, self.eps = betas, eps
        self.lam = np.full(num_constraints, float(init))
        self.exp_avg = np.zeros(num_constraints)
        self.exp_avg_sq = np.zeros(num_constraints)
        self.steps = 0

    @property
    def value(self) -> np.ndarray:
        """The current multipliers λ (K,) (a copy)."""
        return self.lam.copy()

    def update(self, violation: np.ndarray) -> np.ndarray:
        """One ascent step with e = Ĵ_c − b (K,); returns the projected λ (K,)."""
        violation = np.asarray(violation, np.float64).reshape(self.lam.shape)
        grad = -violation  # d/dλ of the multiplier loss −λ·e
        self.steps += 1
        if self.optimizer == "adam":
            beta1, beta2 = self.betas
            self.exp_avg = beta1 * self.exp_avg + (1.0 - beta1) * grad
            self.exp_avg_sq = beta2 * self.exp_avg_sq + (1.0 - beta2) * grad * grad
            bias1 = 1.0 - beta1**self.steps
            bias2_sqrt = math.sqrt(1.0 - beta2**self.steps)
            denom = np.sqrt(self.exp_avg_sq) / bias2_sqrt + self.eps
            self.lam = self.lam - self.lr / bias1 * self.exp_avg / denom
        else:
            self.lam = self.lam - self.lr * grad
        self.lam = np.clip(self.lam, 0.0, self.upper)
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {
            "lambda": self.lam.tolist(),
            "exp_avg": self.exp_avg.tolist(),
            "exp_avg_sq": self.exp_avg_sq.tolist(),
            "steps": self.steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        lam = np.asarray(state["lambda"], np.float64)
        if lam.shape != self.lam.shape:
            raise ValueError(f"multiplier state has shape {lam.shape}, not {self.lam.shape}")
        self.lam = lam
        self.exp_avg = np.asarray(state["exp_avg"], np.float64)
        self.exp_avg_sq = np.asarray(state["exp_avg_sq"], np.float64)
        self.steps = int(state["steps"])


class PIDLagrange:
    """Positional PID-Lagrangian multipliers for K constraints (algorithms.md §4, OmniSafe).

    Per update, with e = Ĵ_c − b:

    1. I ← max(0, I + K_i e) (I_0 = ``i_init``); with ``diff_norm`` also I ≤ 1;
    2. P ← α_p P + (1 − α_p) e (P_0 = 0);
    3. J̄ ← α_d J̄ + (1 − α_d) Ĵ_c (J̄_0 = 0); D = max(0, J̄ − J̄_hist[0]), where J̄_hist is a
       FIFO of the last ``d_delay`` values of J̄ (initially one 0), pushed after computing D;
    4. λ = max(0, K_p P + I + K_d D); with ``diff_norm`` λ ≤ 1; with neither ``diff_norm``
       nor ``sum_norm`` λ ≤ ``penalty_max`` (so with the default ``sum_norm`` it is inert).

    λ before the first update is 0, as OmniSafe's ``_cost_penalty``.
    """

    def __init__(
        self,
        num_constraints: int,
        kp: float,
        ki: float,
        kd: float,
        d_delay: int,
        alpha_p: float,
        alpha_d: float,
        i_init: float,
        sum_norm: bool = True,
        diff_norm: bool = False,
        penalty_max: float = math.inf,
    ) -> None:
        if num_constraints < 1:
            raise ValueError("num_constraints must be at least 1")
        if d_delay < 1:
            raise ValueError("d_delay must be at least 1")
        self.kp, self.ki, self.kd = kp, ki, kd
        self.d_delay = d_delay
        self.alpha_p, self.alpha_d = alpha_p, alpha_d
        self.sum_norm, self.diff_norm, self.penalty_max = sum_norm, diff_norm, penalty_max
        k = num_constraints
        self.integral = np.full(k, float(i_init))
        self.proportional = np.zeros(k)
        self.derivative = np.zeros(k)
        self.cost_ema = np.zeros(k)
        self.history: deque[np.ndarray] = deque([np.zeros(k)], maxlen=d_delay)
        self.lam = np.zeros(k)

    @property
    def value(self) -> np.ndarray:
        """The current multipliers λ (K,) (a copy)."""
        return self.lam.copy()

    def update(self, jc: np.ndarray, limits: np.ndarray) -> np.ndarray:
        """One PID step from the cost estimate Ĵ_c (K,) and limits b (K,); returns λ (K,)."""
        jc = np.asarray(jc, np.float64).reshape(self.lam.shape)
        error = jc - np.asarray(limits, np.float64)
        self.integral = np.maximum(0.0, self.integral + self.ki * error)
        if self.diff_norm:
            self.integral = np.minimum(self.integral, 1.0)
        self.proportional = self.alpha_p * self.proportional + (1.0 - self.alpha_p) * error
        self.cost_ema = self.alpha_d * self.cost_ema + (1.0 - self.alpha_d) * jc
        self.derivative = np.maximum(0.0, self.cost_ema - self.history[0])
        self.history.append(self.cost_ema.copy())
        lam = self.kp * self.proportional + self.integral + self.kd * self.derivative
        lam = np.maximum(0.0, lam)
        if self.diff_norm:
            lam = np.minimum(lam, 1.0)
        if not (self.diff_norm or self.sum_norm):
            lam = np.minimum(lam, self.penalty_max)
        self.lam = lam
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {
            "lambda": self.lam.tolist(),
            "integral": self.integral.tolist(),
            "proportional": self.proportional.tolist(),
            "derivative": self.derivative.tolist(),
            "cost_ema": self.cost_ema.tolist(),
            "history": [h.tolist() for h in self.history],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        lam = np.asarray(state["lambda"], np.float64)
        if lam.shape != self.lam.shape:
            raise ValueError(f"multiplier state has shape {lam.shape}, not {self.lam.shape}")
        self.lam = lam
        self.integral = np.asarray(state["integral"], np.float64)
        self.proportional = np.asarray(state["proportional"], np.float64)
        self.derivative = np.asarray(state["derivative"], np.float64)
        self.cost_ema = np.asarray(state["cost_ema"], np.float64)
        self.history = deque(
            (np.asarray(h, np.float64) for h in state["history"]), maxlen=self.d_delay
        )


def combined_advantage(
    adv_r: torch.Tensor, adv_c: torch.Tensor, lam: torch.Tensor
) -> torch.Tensor:
    """Â^L = (Â − Σ_k λ_k Â^c_k) / (1 + Σ_k λ_k), ``adv_r (B,)``, ``adv_c (B, K)``, ``lam (K,)``.

    The (1 + λ) normalisation is OmniSafe's (issue #234): the step interpolates between reward
    ascent (λ = 0) and pure cost descent (λ → ∞). For K > 1 the multipliers add up in the
    normaliser (OmniSafe has a single cost; this is the natural extension and equals it at K = 1).
    """
    return (adv_r - (adv_c * lam).sum(-1)) / (1.0 + lam.sum())
