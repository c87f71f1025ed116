"""Policy and value networks (``docs/algorithms.md`` §1.5).

* :class:`GaussianActor`: MLP (tanh hidden layers, linear output) for the mean of a diagonal
  Gaussian, with a state-independent learnable log-std vector initialised to 0 (std 1).
* :class:`StackedCritics`: ``H`` independent MLP critics with scalar outputs (the reward critic
  and one cost critic per constraint) evaluated together with batched matrix products. Each head
  has its own weights, so this is exactly ``H`` separate critics, computed in one pass: it cuts
  the per-minibatch operator count, which dominates CPU training time for 64-64 networks.

Both also have a hand-written backward (:func:`mlp_forward_saving`, :func:`mlp_backward_into`)
that the training loop uses instead of autograd for the MLP trunk: the same arithmetic as
autograd's (a test compares them), in about a third of the operator calls.

Weights use PyTorch's default ``nn.Linear`` initialisation, Kaiming-uniform with a = sqrt(5),
which is what OmniSafe's ``kaiming_uniform`` option gives (biases U(±1/sqrt(fan_in))).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.autograd import forward_ad

LOG_2PI = math.log(2.0 * math.pi)
_tanh_backward = torch.ops.aten.tanh_backward
_is_wrapped = torch._C._functorch.is_functorch_wrapped_tensor


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``torch.tanh(x)``; a fresh activation outside autograd goes through numpy's kernel, in
    place.

    torch 2.13's float32 ``tanh`` on CPU takes ~2.3 ns per element on the AVX-512 cores this
    project is timed on; numpy's vectorised one ~0.17 ns (``bench/RESULTS.md``, "Issue 11,
    fifteenth session"). Both are faithful to float32 (within 0.51 and 1.37 ulp of the exact
    value, measured); the rollout's numpy actor already uses numpy's. Anything autograd,
    ``torch.func``, forward-mode AD or ``torch.compile`` sees keeps ``torch.tanh``: only
    tensors that nothing differentiates, that are plain CPU float32 and contiguous, and that
    the caller owns (the result of the product just before) are overwritten.
    """
    if (
        x.dtype == torch.float32
        and not x.requires_grad
        and not torch.is_grad_enabled()
        and x.device.type == "cpu"
        and x.is_contiguous()
        and not _is_wrapped(x)
        and forward_ad._current_level < 0  # no forward-mode dual tensors about
        and not torch.compiler.is_compiling()
    ):
        a = x.numpy()
        np.tanh(a, out=a)
        return x
    return torch.tanh(x)


def _uniform_init(weight: torch.Tensor, bias: torch.Tensor, fan_in: int) -> None:
    bound = 1.0 / math.sqrt(fan_in)  # = nn.Linear's default (kaiming_uniform, a=sqrt(5))
    nn.init.uniform_(weight, -bound, bound)
    nn.init.uniform_(bias, -bound, bound)


class DenseMLP(nn.Module):
    """tanh MLP with a linear output, ``weight (in, out)`` per layer, computed with ``addmm``.

    Numerically an ``nn.Sequential`` of ``nn.Linear``/``nn.Tanh``; ``addmm`` on the
    ``(in, out)`` layout is about twice as fast as ``nn.Linear`` for 64-wide layers on CPU.
    """

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int) -> None:
        super().__init__()
        sizes = [in_dim, *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            self.weights.append(nn.Parameter(torch.empty(fan_in, fan_out)))
            self.biases.append(nn.Parameter(torch.empty(fan_out)))
            _uniform_init(self.weights[-1], self.biases[-1], fan_in)
        # Plain tuples for the training fast path (forward_saving / backward_into): iterating a
        # ParameterList costs microseconds per element, per minibatch. forward() reads the
        # registered parameters, so torch.func.functional_call can substitute them.
        self.layer_params = (tuple(self.weights), tuple(self.biases))

    def forward_saving(self, x: torch.Tensor) -> list[torch.Tensor]:
        """:func:`mlp_forward_saving` of this MLP: ``[x, h_1, ..., y]``, no autograd."""
        return mlp_forward_saving(*self.layer_params, x)

    def backward_into(self, outputs: Sequence[torch.Tensor], grad_y: torch.Tensor) -> None:
        """Write this MLP's parameter gradients for ``dL/dy = grad_y`` (overwriting)."""
        mlp_backward_into(*self.layer_params, outputs, grad_y)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.addmm(b, x, w)
            if i < last:
                x = tanh(x)
        return x


@torch.no_grad()
def mlp_forward_saving(
    weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor], x: torch.Tensor
) -> list[torch.Tensor]:
    """Forward pass of a tanh MLP without autograd, keeping what the backward needs.

    ``weights[i]`` is ``(in, out)``, or ``(H, in, out)`` for ``H`` stacked MLPs (then ``x`` is
    ``(H, B, in)`` and biases ``(H, 1, out)``). Returns ``[x, h_1, ..., h_L, y]``: the input,
    every hidden layer's tanh output and the linear output.
    """
    linear = torch.baddbmm if x.dim() == 3 else torch.addmm
    outputs = [x]
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
        x = linear(b, x, w)
        if i < last:
            x = tanh(x)
        outputs.append(x)
    return outputs


@torch.no_grad()
def mlp_backward_into(
    weights: Sequence[torch.Tensor],
    biases: Sequence[torch.Tensor],
    outputs: Sequence[torch.Tensor],
    grad_y: torch.Tensor,
) -> None:
    """Backward pass of :func:`mlp_forward_saving` given ``dL/dy``: writes ``dL/dW`` and
    ``dL/db`` into each parameter's ``.grad`` (overwriting it; allocated if missing)."""
    batched = grad_y.dim() == 3
    matmul = torch.bmm if batched else torch.mm
    grad = grad_y
    for i in range(len(weights) - 1, -1, -1):
        w, b = weights[i], biases[i]
        for p in (w, b):
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        matmul(outputs[i].transpose(-2, -1), grad, out=w.grad)
        torch.sum(grad, dim=-2, keepdim=batched, out=b.grad)
        if i:
            grad = _tanh_backward(matmul(grad, w.transpose(-2, -1)), outputs[i])


class GaussianActor(nn.Module):
    """Diagonal Gaussian policy over the unscaled action space."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.mean_net = DenseMLP(obs_dim, hidden, act_dim)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs (B, obs_dim) -> (mean (B, act_dim), log_std (act_dim,))``."""
        return self.mean_net(obs), self.log_std


def gaussian_log_prob(
    action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over the last axis: ``(B, A) -> (B,)``."""
    return gaussian_log_prob_from_z((action - mean) * torch.exp(-log_std), log_std)


def gaussian_log_prob_from_z(z: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """:func:`gaussian_log_prob` given the standardized sample ``z = (a - mean) / std``."""
    # z * z rather than z.square(): no Python scalar to wrap and cast, forward or backward
    # (this runs on every minibatch; see bench/RESULTS.md).
    return -(z * z).sum(-1) * 0.5 - (log_std.sum() + 0.5 * LOG_2PI * log_std.shape[-1])


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """``KL(p || q)`` of diagonal Gaussians, summed over action dims: ``(B, A) -> (B,)``.

    ``0.5 Σ_j [σ_p²/σ_q² − 1 − 2 log(σ_p/σ_q) + (μ_p − μ_q)²/σ_q²]``. The σ-only part is summed
    at the log-stds' own shape: once, not once per state, for state-independent ``(A,)`` log-stds.
    """
    return gaussian_kl_terms(mean_p, log_std_p, mean_q, log_std_q)[0]


def gaussian_kl_terms(
    mean_p: torch.Tensor,
    log_std_p: torch.Tensor,
    mean_q: torch.Tensor,
    log_std_q: torch.Tensor,
    inv_var_q: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`gaussian_kl` and the pieces its gradient in p is made of:
    ``(kl, μ_p − μ_q, 1/σ_q², σ_p²/σ_q²)``; ``inv_var_q`` may be passed in precomputed."""
    two_log_ratio = 2.0 * (log_std_p - log_std_q)
    var_ratio = torch.exp(two_log_ratio)
    sigma_part = (var_ratio - two_log_ratio).sum(-1) - mean_p.shape[-1]
    diff = mean_p - mean_q
    if inv_var_q is None:
        inv_var_q = torch.exp(-2.0 * log_std_q)
    return 0.5 * ((diff * diff * inv_var_q).sum(-1) + sigma_part), diff, inv_var_q, var_ratio


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian with state-independent ``log_std`` (a scalar)."""
    return (log_std + 0.5 * (1.0 + LOG_2PI)).sum()


class StackedCritics(nn.Module):
    """``heads`` independent MLPs ``obs -> scalar``, evaluated together.

    Parameters are stored per layer as ``weight (H, in, out)`` and ``bias (H, 1, out)``; head
    ``h`` is the slice ``[h]``. ``forward(obs (B, obs_dim)) -> (H, B)``.
    """

    def __init__(self, heads: int, obs_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.heads = heads
        sizes = [obs_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            self.weights.append(nn.Parameter(torch.empty(heads, fan_in, fan_out)))
            self.biases.append(nn.Parameter(torch.empty(heads, 1, fan_out)))
            _uniform_init(self.weights[-1], self.biases[-1], fan_in)
        # Plain tuples for the training fast path (forward_saving / backward_into): iterating a
        # ParameterList costs microseconds per element, per minibatch. forward() reads the
        # registered parameters, so torch.func.functional_call can substitute them.
        self.layer_params = (tuple(self.weights), tuple(self.biases))

    def forward_saving(self, obs: torch.Tensor) -> list[torch.Tensor]:
        """:func:`mlp_forward_saving` of all heads: ``[x, h_1, ..., v]``, ``v`` ``(H, B, 1)``."""
        x = obs.unsqueeze(0).expand(self.heads, *obs.shape)
        return mlp_forward_saving(*self.layer_params, x)

    def backward_into(self, outputs: Sequence[torch.Tensor], grad_v: torch.Tensor) -> None:
        """Write every head's parameter gradients for ``dL/dv = grad_v (H, B, 1)``."""
        mlp_backward_into(*self.layer_params, outputs, grad_v)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.unsqueeze(0).expand(self.heads, *obs.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = tanh(x)
        return x.squeeze(-1)

    @torch.no_grad()
    def clip_grad_norm_per_head(self, max_norm: float) -> torch.Tensor:
        """Clip each head's gradient to ``max_norm`` separately; return the pre-clip norms."""
        grads = [p.grad for p in self.parameters()]
        norms = torch.cat([g.reshape(self.heads, -1) for g in grads], 1).norm(dim=1)
        coef = torch.clamp(max_norm / (norms + 1e-6), max=1.0)
        torch._foreach_mul_(grads, [coef.view(-1, 1, 1)] * len(grads))
        return norms
