"""Dense products of many rows by one small weight, ``x @ wᵀ + b (+ other)``, on oneDNN.

For float32 ``torch.addmm`` calls MKL's ``sgemm``. On the AMD EPYC cores this project is
timed on, MKL runs its AVX2 kernels (1024³ at ~92 GFLOP/s on one core), while oneDNN, which
picks its kernels by instruction set rather than by vendor, runs AVX-512 ones: a product of
2 048 rows by a 64 × 64 weight takes ~90 µs there against ~190 µs in MKL
(``bench/RESULTS.md``, "Issue 11, fifteenth session"). oneDNN also costs ~18 µs per call
where MKL costs ~2 µs, so it only pays for blocks of many rows: the Fisher-vector product of
CPO (``algos/trust_region.py``) runs on it; the 64-row minibatch steps stay on MKL.

:func:`linear` is the one entry point. It uses oneDNN for contiguous float32 CPU tensors
when this torch has it (``torch.ops.mkldnn._linear_pointwise``, the kernel behind
``torch.compile``'s fused linear layers on CPU) and ``torch.addmm`` otherwise (other dtypes,
such as the float64 of the tests' exact references, or a torch built without oneDNN). The
two sum the same products in other orders: their results agree to float rounding, not bit
for bit.
"""

from __future__ import annotations

import torch

_available: bool | None = None


def onednn_available() -> bool:
    """Whether this torch runs float32 linear layers on oneDNN (probed once, on a tiny product
    checked against ``addmm``)."""
    global _available
    if _available is None:
        _available = _probe()
    return _available


def _probe() -> bool:
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        op = torch.ops.mkldnn._linear_pointwise
        x = torch.arange(6.0).view(2, 3)
        w = torch.arange(12.0).view(4, 3) / 8.0
        b = torch.ones(4)
        got = op(x, w, b, "none", [], "")
        added = op.binary(x, got, w, None, "add")
    except (AttributeError, RuntimeError, NotImplementedError):
        return False
    want = torch.addmm(b, x, w.T)
    return torch.equal(got, want) and torch.equal(added, torch.addmm(want, x, w.T))


def _onednn(x: torch.Tensor, weight: torch.Tensor) -> bool:
    return (
        x.dtype == torch.float32
        and weight.dtype == torch.float32
        and x.device.type == "cpu"
        and x.dim() == 2
        and x.is_contiguous()
        and (weight.is_contiguous() or weight.T.is_contiguous())
        and onednn_available()
    )


def linear(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    other: torch.Tensor | None = None,
) -> torch.Tensor:
    """``x (M, K) @ weight (N, K)ᵀ``, plus ``bias (N,)`` and ``other (M, N)`` where given: the
    layout of ``nn.Linear``'s weight. A new tensor; no autograd (callers run under
    ``torch.no_grad``).

    oneDNN takes ``x`` row-contiguous and ``weight`` either row-contiguous or the transpose
    of a row-contiguous ``(K, N)`` (it reads both layouts natively; a strided ``x`` it would
    first copy, at twice the cost of the product)."""
    if _onednn(x, weight) and (other is None or other.is_contiguous()):
        op = torch.ops.mkldnn._linear_pointwise
        if other is None:
            return op(x, weight, bias, "none", [], "")
        return op.binary(x, other, weight, bias, "add")
    if other is None:
        if bias is None:
            return x @ weight.T
        return torch.addmm(bias, x, weight.T)
    out = torch.addmm(other, x, weight.T)
    return out if bias is None else out.add_(bias)
