"""The faster CPU kernels: ``core/dense.linear`` (oneDNN's products where it runs them,
``addmm``'s elsewhere) and ``core/networks.tanh`` (numpy's outside autograd)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import forward_ad
from torch.profiler import profile

from acpo_learner.core import dense, networks

ONEDNN_OP = "mkldnn::_linear_pointwise"


def _onednn_calls(fn) -> tuple[object, int]:
    with profile() as prof:
        result = fn()
    return result, sum(e.count for e in prof.key_averages() if e.key.startswith(ONEDNN_OP))


def _operands(m: int, k: int, n: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(m * 1000 + k * 10 + n)
    x = torch.randn(m, k, generator=g, dtype=dtype)
    w = torch.randn(n, k, generator=g, dtype=dtype)
    b = torch.randn(n, generator=g, dtype=dtype)
    other = torch.randn(m, n, generator=g, dtype=dtype)
    return x, w, b, other


@pytest.mark.parametrize("shape", [(2048, 64, 64), (2048, 17, 64), (64, 2048, 6), (1, 3, 2)])
@pytest.mark.parametrize("onednn", [True, False], ids=["onednn", "addmm"])
def test_linear_is_the_affine_product_to_float32_rounding(monkeypatch, shape, onednn):
    if onednn and not dense.onednn_available():
        pytest.skip("this torch has no oneDNN linear")
    monkeypatch.setattr(dense, "_available", onednn)
    x, w, b, other = _operands(*shape)
    exact = x.double() @ w.double().T
    scale = float(exact.abs().max())
    for bias, add, want in [
        (None, None, exact),
        (b, None, exact + b.double()),
        (None, other, exact + other.double()),
        (b, other, exact + b.double() + other.double()),
    ]:
        got, calls = _onednn_calls(lambda bias=bias, add=add: dense.linear(x, w, bias, add))
        assert got.shape == want.shape and got.dtype == torch.float32
        torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * scale)
        assert calls == (1 if onednn else 0)


def test_linear_leaves_its_operands_untouched():
    x, w, b, other = _operands(300, 20, 30)
    kept = [t.clone() for t in (x, w, b, other)]
    dense.linear(x, w, b, other)
    dense.linear(x, w, b)
    for t, k in zip((x, w, b, other), kept, strict=True):
        assert torch.equal(t, k)


def test_what_onednn_does_not_take_is_addmm_bit_for_bit():
    """float64 (the exact references of the tests) and strided operands are ``addmm``'s."""
    x, w, b, other = _operands(500, 64, 64, torch.float64)
    got, calls = _onednn_calls(lambda: dense.linear(x, w, b, other))
    assert calls == 0
    assert torch.equal(got, torch.addmm(other, x, w.T).add_(b))
    x32, w32, b32, _ = _operands(64, 500, 64)
    strided = x32.T  # (500, 64), not contiguous
    got, calls = _onednn_calls(lambda: dense.linear(strided, w32[:, :64].contiguous(), b32))
    assert calls == 0
    assert torch.equal(got, torch.addmm(b32, strided, w32[:, :64].T))


def test_the_probe_answers_what_this_torch_can_do(monkeypatch):
    monkeypatch.setattr(dense, "_available", None)
    available = dense.onednn_available()
    assert available == (
        torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    )
    monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: False)
    monkeypatch.setattr(dense, "_available", None)
    assert dense.onednn_available() is False
    x, w, b, _ = _operands(2048, 64, 64)
    got, calls = _onednn_calls(lambda: dense.linear(x, w, b))
    assert calls == 0 and torch.equal(got, torch.addmm(b, x, w.T))


# ---------------------------------------------------------------- networks.tanh


def test_tanh_outside_autograd_is_numpys_in_place_and_faithful():
    x = torch.linspace(-9.0, 9.0, 40_001)
    x = torch.cat([x, torch.randn(10_000) * 1e-5])
    exact = torch.tanh(x.double())
    with torch.no_grad():
        y = networks.tanh(x.clone())
        kept = x.clone()
        z = networks.tanh(kept)
    assert z is kept  # overwritten, not copied
    ulp = torch.from_numpy(np.spacing(exact.abs().float().numpy())).double()
    assert float(((y.double() - exact).abs() / ulp).max()) <= 2.0
    assert np.array_equal(y.numpy(), np.tanh(x.numpy()))


@pytest.mark.parametrize(
    "case",
    ["grad", "requires_grad_under_no_grad", "float64", "strided", "vmap", "dual"],
)
def test_tanh_leaves_to_torch_what_autograd_or_a_transform_sees(case):
    x = torch.randn(300, 64)
    if case == "grad":
        x.requires_grad_(True)
        y = networks.tanh(x)
        assert y is not x
        (g,) = torch.autograd.grad(y.sum(), x)
        torch.testing.assert_close(g, 1.0 - torch.tanh(x.detach()) ** 2)
        return
    with torch.no_grad():
        if case == "requires_grad_under_no_grad":
            x.requires_grad_(True)
            y = networks.tanh(x)
        elif case == "float64":
            x = x.double()
            y = networks.tanh(x)
        elif case == "strided":
            x = x.T
            y = networks.tanh(x)
        elif case == "vmap":
            y = torch.vmap(networks.tanh)(x)
        else:
            with forward_ad.dual_level():
                dual = forward_ad.make_dual(x, torch.ones_like(x))
                primal, tangent = forward_ad.unpack_dual(networks.tanh(dual))
            torch.testing.assert_close(tangent, 1.0 - torch.tanh(x) ** 2)
            y = primal
    assert y is not x
    assert torch.equal(y, torch.tanh(x))
