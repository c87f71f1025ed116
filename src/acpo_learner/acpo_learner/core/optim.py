"""A lean Adam and gradient-norm clipping for small networks on CPU.

Same mathematics as ``torch.optim.Adam`` (no weight decay, no amsgrad) and
``torch.nn.utils.clip_grad_norm_``; a test checks both against PyTorch's. They exist because,
for 64-64 networks, the bookkeeping around ``torch.optim`` (hooks, dtype/device checks, one
``.to()`` per tensor) costs several times the arithmetic: with two optimizers stepping after
every minibatch it was the largest item of the update profile (``bench/RESULTS.md``). The
arithmetic itself runs as PyTorch's fused Adam kernel over all parameters.
"""

from __future__ import annotations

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
        self._step_tensor = torch.zeros(())  # the fused kernel reads the step count from it

    def zero_grad(self) -> None:
        """Zero the gradients in place (they may be views of a flat buffer, see
        :func:`flatten_parameters`); autograd then accumulates into them."""
        for p in self.params:
            if p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One update with the gradients in ``p.grad`` (all parameters must have one).

        Runs PyTorch's fused CPU Adam kernel (what ``torch.optim.Adam(fused=True)`` calls):
        one operator call per step instead of seven ``_foreach`` ones.
        """
        self.step_count += 1
        self._step_tensor.fill_(self.step_count)
        beta1, beta2 = self.betas
        torch._fused_adam_(
            self.params,
            [p.grad for p in self.params],
            self.exp_avg,
            self.exp_avg_sq,
            [],
            [self._step_tensor] * len(self.params),
            lr=self.lr,
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=self.eps,
            amsgrad=False,
            maximize=False,
        )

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
    """Scale the gradients of ``params`` so that their joint L2 norm is at most ``max_norm``.

    The factor is ``min(1, max_norm / (norm + 1e-6))``, as in PyTorch's; gradients that need
    no scaling are left alone rather than multiplied by 1 (same result, two kernels fewer).
    """
    grads = [p.grad for p in params]
    if len(grads) == 1:
        total = torch.linalg.vector_norm(grads[0])
    else:
        total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    if float(total) + 1e-6 > max_norm:
        torch._foreach_mul_(grads, max_norm / (total + 1e-6))
    return total


def flatten_parameters(params: list[torch.nn.Parameter], heads: int = 1) -> torch.Tensor:
    """Move ``params`` into one flat tensor and their gradients into one flat gradient.

    Each parameter becomes a view of the returned tensor and its ``.grad`` a view of the
    returned tensor's ``.grad`` (autograd accumulates into it in place; zero it, never set it
    to ``None``). An optimizer or a norm over the flat pair is then one kernel instead of one
    per parameter: for the 64-64 networks here, Adam went from ~150 operator calls per step
    to ~10. In-place updates of the flat tensor do not bump the parameters' version counters;
    code caching parameter values must be told (``Policy.invalidate``).

    With ``heads = H`` every parameter has a leading head axis (shape ``(H, ...)``) and the
    buffer is laid out head-major: ``flat.view(H, -1)[h]`` holds all of head ``h``'s
    parameters, so per-head norms and scalings are a reshape and one kernel.
    """
    if heads != 1 and any(p.shape[0] != heads for p in params):
        raise ValueError(f"every parameter needs a leading axis of {heads} heads")
    with torch.no_grad():
        per_head = sum(p.numel() for p in params) // heads
        flat = torch.empty(heads * per_head, dtype=params[0].dtype)
        flat.grad = torch.zeros(heads * per_head, dtype=params[0].dtype)
        table, grad_table = flat.view(heads, per_head), flat.grad.view(heads, per_head)
        offset = 0
        for p in params:
            n = p.numel() // heads
            view = table[:, offset : offset + n].view(p.shape)
            view.copy_(p)
            p.data = view
            p.grad = grad_table[:, offset : offset + n].view(p.shape)
            offset += n
    return flat
