"""Trust-region machinery shared by second-order methods (CPO, ``docs/algorithms.md`` §7).

* :func:`conjugate_gradient`: solves ``H x = b`` for a symmetric positive-definite ``H`` known
  only through its products ``v -> H v`` (Hestenes & Stiefel; as in TRPO, Schulman et al. 2015,
  and CPO, Achiam et al. 2017).
* :func:`gaussian_fisher_vector_product`: ``v -> (∇²_θ KL_D + damping I) v``, the Hessian of the
  mean-over-states ``KL(π_old || π_θ)`` of the Gaussian actor at ``θ = θ_old`` (where it equals
  the Fisher information), plus the damping term of §7 step 2.
* Flat-parameter helpers: the actor's parameters as one vector, to read, write and
  differentiate.
* :func:`backtracking_line_search` with the acceptance rule :func:`accepts` of §7 step 6: a pure
  function of a callable that evaluates the candidate ``θ_old + β^j Δθ``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from acpo_learner.core.dense import linear
from acpo_learner.core.networks import GaussianActor, gaussian_kl, mlp_forward_saving

FisherProduct = Callable[[torch.Tensor], torch.Tensor]


# ---------------------------------------------------------------- flat parameters
def flat_params(params: Sequence[torch.Tensor]) -> torch.Tensor:
    """The parameters concatenated into one detached vector ``(P,)`` (a copy)."""
    return torch.cat([p.detach().reshape(-1) for p in params])


@torch.no_grad()
def set_flat_params_(params: Sequence[torch.Tensor], flat: torch.Tensor) -> None:
    """Write the vector ``flat (P,)`` back into ``params`` in place (inverse of flat_params)."""
    sizes = [p.numel() for p in params]
    if flat.numel() != sum(sizes):
        raise ValueError(f"flat vector has {flat.numel()} entries for {sum(sizes)} parameters")
    for p, chunk in zip(params, flat.split(sizes), strict=True):
        p.copy_(chunk.view_as(p))


def flat_grad(
    output: torch.Tensor,
    params: Sequence[torch.Tensor],
    retain_graph: bool | None = None,
    create_graph: bool = False,
) -> torch.Tensor:
    """``∇_θ output`` as one vector ``(P,)`` (zeros for parameters ``output`` ignores).

    ``retain_graph`` defaults to ``create_graph``, as in ``torch.autograd.grad``.
    """
    grads = torch.autograd.grad(
        output,
        list(params),
        retain_graph=retain_graph,
        create_graph=create_graph,
        allow_unused=True,
    )
    return torch.cat(
        [
            (torch.zeros_like(p) if g is None else g).reshape(-1)
            for g, p in zip(grads, params, strict=True)
        ]
    )


# ---------------------------------------------------------------- conjugate gradient
def conjugate_gradient(
    fvp: FisherProduct, b: torch.Tensor, iters: int, residual_tol: float
) -> torch.Tensor:
    """Approximate ``H^{-1} b`` with at most ``iters`` conjugate-gradient iterations from 0.

    Stops early once the squared residual ``‖b − H x‖²`` is below ``residual_tol`` (the
    convention of the TRPO/CPO reference code). Unlike OmniSafe's version no ε is added to
    the denominators: an exact solve (zero residual, or zero curvature along a direction) ends
    the iteration instead of biasing the step.
    """
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rdotr = torch.dot(r, r)
    for _ in range(iters):
        if rdotr <= residual_tol:
            break
        z = fvp(p)
        curvature = torch.dot(p, z)
        if curvature <= 0.0:
            break  # H is not positive definite along p (or p vanished): keep x so far
        alpha = rdotr / curvature
        x += alpha * p
        r -= alpha * z
        new_rdotr = torch.dot(r, r)
        p = r + (new_rdotr / rdotr) * p
        rdotr = new_rdotr
    return x


# ---------------------------------------------------------------- Fisher-vector product
#: States per block of :func:`gaussian_fisher_vector_product`: a block's activations and
#: tangents (2 048 × 64 floats, 512 KiB each) stay in a core's L2 cache between the forward
#: and the backward half of a product, where whole-batch ones (5 MB at 20 000 states) are
#: read back from memory by every elementwise step; smaller blocks lose it again to the
#: per-call cost of the products (``bench/RESULTS.md``, 2026-12-18 and 2026-12-25).
FISHER_BLOCK_ROWS = 2048


@torch.no_grad()
def gaussian_fisher_vector_product(
    actor: GaussianActor,
    obs: torch.Tensor,
    mean_old: torch.Tensor,
    log_std_old: torch.Tensor,
    damping: float,
    block_rows: int = FISHER_BLOCK_ROWS,
) -> FisherProduct:
    """``v -> (∇²_θ KL_D(θ) + damping I) v`` with ``KL_D`` the mean over ``obs (N, obs_dim)`` of
    ``KL(π_old(·|s) || π_θ(·|s))`` (summed over action dims), at ``θ = θ_old``: the actor's
    current parameters must be π_old's (CPO evaluates it there), of which ``log_std_old
    (act_dim,)`` is the log-std (``mean_old`` = μ(θ_old) is implied).

    There the first-order term of the KL vanishes and its Hessian is the Gaussian policy's
    Fisher information, ``F = (1/N) Σ_s J_sᵀ diag(σ⁻²) J_s`` for the mean network's Jacobian
    ``J_s``, plus ``2 I`` on the log-stds (no cross terms). A product is one forward-mode pass
    (``J v``) and one backward pass (``Jᵀ u``) through the tanh MLP, on activations computed
    once: the same numbers as differentiating the KL twice (:func:`kl_hessian_vector_product`,
    which a test compares) at about half its cost; the 15-iteration conjugate gradients of
    CPO spend most of its update in these products.

    The sum over states runs in blocks of ``block_rows`` states (:data:`FISHER_BLOCK_ROWS`),
    each block's ``Jᵀ u`` added into the result: the same product, summed in another order
    (equal to float rounding for any ``block_rows``).

    How the products are laid out (the arithmetic is the one above; ``bench/RESULTS.md``,
    "Issue 11, fifteenth session"): the products of many rows by a layer's weight run on
    :func:`acpo_learner.core.dense.linear` (oneDNN in float32: twice MKL's rate on the AVX-512
    cores it is timed on). A hidden layer's two forward products (its input times ``dW``, the
    previous tangent times ``W``) are one, on the two side by side. The output layer, only
    ``act_dim`` wide, and the whole backward work on transposed ``(width, rows)`` operands,
    whose products have long rows: MKL takes ~4× longer for a 2 048 × 64 by 64 × 6 product
    than for its transpose, and the weight gradients are then products of two row-contiguous
    operands. Per HalfCheetah product (20 000 states): 8.7 ms, against 14.0 ms for the same
    sums in the row-major layout on MKL.
    """
    del mean_old
    if block_rows < 1:
        raise ValueError(f"block_rows must be >= 1, got {block_rows}")
    net = actor.mean_net
    weights, biases = net.layer_params
    hidden = len(weights) - 1  # hidden layers; layer `hidden` is the output layer
    outputs = mlp_forward_saving(weights, biases, obs)  # [x, h_1, ..., y]
    slopes = [1.0 - h * h for h in outputs[1:-1]]  # tanh' at each hidden layer
    n = obs.shape[0]
    blocks = []  # per block: what the forward and what the backward half of a product reads
    for start in range(0, n, block_rows):
        rows = slice(start, start + block_rows)
        slope = [s[rows] for s in slopes]
        # Layer i > 0 takes [its input | the tangent of layer i - 1] (rows, 2 · in) times
        # [dW_i ; W_i]: one product of twice the depth in place of two. The left halves are
        # the inputs (filled here), the right halves are written by every product.
        stacked = [torch.cat([x[rows], torch.empty_like(x[rows])], 1) for x in outputs[1:-1]]
        inputs = [obs[rows], *(x[:, : x.shape[1] // 2] for x in stacked)]
        # The backward runs on (width, rows) operands: every hidden layer's input and tanh'.
        inputs_t = [x.T.contiguous() for x in inputs[:hidden]]
        slope_t = [s.T.contiguous() for s in slope]
        blocks.append(((inputs[0], slope, stacked), (inputs[hidden], inputs_t, slope_t)))
    del outputs  # the blocks hold what the products read
    params = list(actor.parameters())
    sizes = [p.numel() for p in params]
    position = {id(p): i for i, p in enumerate(params)}
    at_w = [position[id(w)] for w in weights]
    at_b = [position[id(b)] for b in biases]
    at_std = position[id(actor.log_std)]
    scale = (torch.exp(-2.0 * log_std_old.detach()) / n).unsqueeze(1)  # σ_old⁻² / N, (A, 1)
    # W_i as dense.linear's (out, in) weight, for the layers past the first; the backward
    # takes W_i itself, (in, out), as the left operand.
    weights_t = [None, *(w.T.contiguous() for w in weights[1:])]

    @torch.no_grad()
    def fvp(v: torch.Tensor) -> torch.Tensor:
        chunks = [c.view_as(p) for c, p in zip(v.split(sizes), params, strict=True)]
        dw_t = [chunks[i].T.contiguous() for i in at_w]
        db = [chunks[i] for i in at_b]
        out = torch.zeros_like(v)
        into = [c.view_as(p) for c, p in zip(out.split(sizes), params, strict=True)]
        into[at_std].copy_(chunks[at_std]).mul_(2.0)
        stacked_w = [  # [dW_i ; W_i] in dense.linear's (out, in) layout, i > 0
            torch.cat([dw_t[i], weights_t[i]], 1) for i in range(1, hidden + 1)
        ]
        for (obs_rows, slope, stacked), (last_input, inputs_t, slope_t) in blocks:
            # J v through the hidden layers, (rows, width), each written into the next
            # layer's stacked input ...
            z = linear(obs_rows, dw_t[0], db[0]) if hidden else None
            for i in range(hidden):
                torch.mul(z, slope[i], out=stacked[i][:, stacked[i].shape[1] // 2 :])
                if i + 1 < hidden:
                    z = linear(stacked[i], stacked_w[i], db[i + 1])
            # ... and the output layer's, transposed: (act_dim, rows), times σ⁻² / N.
            if hidden:
                grad_t = torch.mm(stacked_w[-1], stacked[-1].T)
            else:
                grad_t = torch.mm(dw_t[0], obs_rows.T)
            grad_t.add_(db[hidden].unsqueeze(1)).mul_(scale)
            # Jᵀ (σ⁻² J v / N), layer by layer on (width, rows) gradients, added block by block.
            into[at_w[hidden]].add_(torch.mm(grad_t, last_input).T)
            into[at_b[hidden]].add_(grad_t.sum(1))
            for i in range(hidden - 1, -1, -1):
                grad_t = linear(weights[i + 1], grad_t.T).mul_(slope_t[i])
                into[at_w[i]].add_(linear(inputs_t[i], grad_t))
                into[at_b[i]].add_(grad_t.sum(1))
        return out.add_(v, alpha=damping)

    return fvp


def kl_hessian_vector_product(
    actor: GaussianActor,
    obs: torch.Tensor,
    mean_old: torch.Tensor,
    log_std_old: torch.Tensor,
    damping: float,
) -> FisherProduct:
    """``v -> (∇²_θ KL_D(θ) + damping I) v`` at the actor's current parameters by
    differentiating the KL twice (Pearlmutter's trick: one gradient graph, one backward per
    product); equals :func:`gaussian_fisher_vector_product` at ``θ = θ_old``."""
    params = list(actor.parameters())
    mean, log_std = actor(obs)
    kl = gaussian_kl(mean_old.detach(), log_std_old.detach(), mean, log_std).mean()
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = flat_grad(torch.dot(grad_kl, v), params, retain_graph=True)
        return hv + damping * v

    return fvp


# ---------------------------------------------------------------- line search
class Candidate(NamedTuple):
    """A line-search candidate measured on the batch, relative to ``θ_old``.

    reward_improvement: ``S_r(θ) − S_r(θ_old)``; cost_change: ``S_c(θ) − S_c(θ_old)`` (in the
    units of the cost check); kl: ``KL_D(π_old || π_θ)``.
    """

    reward_improvement: float
    cost_change: float
    kl: float


class LineSearchResult(NamedTuple):
    """accepted_index: 1-based backtrack index ``j + 1`` of the accepted step, 0 if none;
    step_fraction: ``β^j`` of the accepted step, 0.0 if none; candidate: the accepted
    candidate, or the last one tried if none was accepted; evaluations: candidates tried."""

    accepted_index: int
    step_fraction: float
    candidate: Candidate | None
    evaluations: int


def accepts(
    candidate: Candidate, max_kl: float, cost_tolerance: float, require_improvement: bool
) -> bool:
    """CPO's acceptance rule (§7 step 6): (i) everything finite, (ii) reward surrogate not
    worse (only if ``require_improvement``), (iii) cost change ≤ ``cost_tolerance``, (iv)
    ``KL ≤ max_kl``."""
    if not all(math.isfinite(v) for v in candidate):
        return False
    if require_improvement and candidate.reward_improvement < 0.0:
        return False
    return candidate.cost_change <= cost_tolerance and candidate.kl <= max_kl


def backtracking_line_search(
    evaluate: Callable[[float], Candidate],
    steps: int,
    decay: float,
    max_kl: float,
    cost_tolerance: float,
    require_improvement: bool,
) -> LineSearchResult:
    """Try the step fractions ``decay**j``, ``j = 0 … steps − 1``, and accept the first one
    whose candidate ``evaluate(fraction)`` passes :func:`accepts`.

    ``evaluate`` may move the parameters; restoring or setting the final ones is the caller's
    job. No accepted step gives ``accepted_index = 0`` and ``step_fraction = 0.0`` (keep θ_old).
    """
    candidate: Candidate | None = None
    for j in range(steps):
        fraction = decay**j
        candidate = evaluate(fraction)
        if accepts(candidate, max_kl, cost_tolerance, require_improvement):
            return LineSearchResult(j + 1, fraction, candidate, j + 1)
    return LineSearchResult(0, 0.0, candidate, steps)
