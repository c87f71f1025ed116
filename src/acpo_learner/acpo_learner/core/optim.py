"""A lean Adam and gradient-norm clipping for small networks on CPU.

Same mathematics as ``torch.optim.Adam`` (no weight decay, no amsgrad) and
``torch.nn.utils.clip_grad_norm_``; a test checks both against PyTorch's. They exist because,
for 64-64 networks, the bookkeeping around ``torch.optim`` (hooks, dtype/device checks, one
``.to()`` per tensor) costs several times the arithmetic: with two optimizers stepping after
every minibatch it was the largest item of the update profile (``bench/RESULTS.md``). The
arithmetic itself runs as a handful of ``torch._foreach_*`` kernels over all parameters.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch


class Adam:
    """Adam (Kingma & Ba) over a fixed list of parameters with one learning rate."""

    def __init__(
        self,
        params: Iterable[torch.Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.step_count = 0
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self) -> None:
        """Zero the gradients in place (they may be views of a flat buffer, see
        :func:`flatten_parameters`); autograd then accumulates into them."""
        for p in self.params:
            if p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One update with the gradients in ``p.grad`` (all parameters must have one)."""
        grads = [p.grad for p in self.params]
        beta1, beta2 = self.betas
        self.step_count += 1
        torch._foreach_lerp_(self.exp_avg, grads, 1.0 - beta1)
        torch._foreach_mul_(self.exp_avg_sq, beta2)
        torch._foreach_addcmul_(self.exp_avg_sq, grads, grads, 1.0 - beta2)
        bias1 = 1.0 - beta1**self.step_count
        bias2_sqrt = math.sqrt(1.0 - beta2**self.step_count)
        denom = torch._foreach_sqrt(self.exp_avg_sq)
        torch._foreach_div_(denom, bias2_sqrt)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(self.params, self.exp_avg, denom, -self.lr / bias1)

    def state_dict(self) -> dict:
        return {
            "lr": self.lr,
            "step": self.step_count,
            "exp_avg": [t.clone() for t in self.exp_avg],
            "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("exp_avg", "exp_avg_sq"):
            tensors = state[name]
            if len(self.params) == 1 and len(tensors) > 1:
                # Per-parameter moments saved before the parameters were flattened.
                tensors = [torch.cat([t.reshape(-1) for t in tensors])]
                state = {**state, name: tensors}
            if len(tensors) != len(self.params) or any(
                t.shape != p.shape for t, p in zip(tensors, self.params, strict=True)
            ):
                raise ValueError(f"optimizer state {name!r} does not match the parameters")
        self.lr = float(state["lr"])
        self.step_count = int(state["step"])
        self.exp_avg = [t.clone() for t in state["exp_avg"]]
        self.exp_avg_sq = [t.clone() for t in state["exp_avg_sq"]]


@torch.no_grad()
def clip_grad_norm_(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale the gradients of ``params`` so that their joint L2 norm is at most ``max_norm``."""
    grads = [p.grad for p in params]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))
    return total


def flatten_parameters(params: list[torch.nn.Parameter]) -> torch.Tensor:
    """Move ``params`` into one flat tensor and their gradients into one flat gradient.

    Each parameter becomes a view of the returned tensor and its ``.grad`` a view of the
    returned tensor's ``.grad`` (autograd accumulates into it in place; zero it, never set it
    to ``None``). An optimizer or a norm over the flat pair is then one kernel instead of one
    per parameter: for the 64-64 networks here, Adam went from ~150 operator calls per step
    to ~10. In-place updates of the flat tensor do not bump the parameters' version counters;
    code caching parameter values must be told (``Policy.invalidate``).
    """
    with torch.no_grad():
        total = sum(p.numel() for p in params)
        flat = torch.empty(total, dtype=params[0].dtype)
        flat.grad = torch.zeros(total, dtype=params[0].dtype)
        offset = 0
        for p in params:
            n = p.numel()
            flat[offset : offset + n].copy_(p.reshape(-1))
            p.data = flat[offset : offset + n].view_as(p)
            p.grad = flat.grad[offset : offset + n].view_as(p)
            offset += n
    return flat
