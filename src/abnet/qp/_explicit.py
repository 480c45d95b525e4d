"""Exact batched QP by active-set enumeration, for the small QPs of CBF layers.

For ``min ½uᵀHu + Fᵀu  s.t.  Au <= b`` with ``H`` positive definite, the optimum satisfies the
KKT conditions with a multiplier supported on a linearly independent set ``S`` of at most ``q``
active rows. For each candidate ``S`` the equality-constrained KKT system has the closed form

    u0 = -H⁻¹F,   λ_S = (A_S H⁻¹ A_Sᵀ)⁻¹ (A_S u0 - b_S),   u = u0 - H⁻¹ A_Sᵀ λ_S,

and ``S`` is optimal iff ``u`` is primal feasible (``Au <= b``) and dual feasible (``λ_S >= 0``).
Every candidate is evaluated for the whole batch with tensor ops (one loop over the candidate
*size*), under ``no_grad``; the selected set is then recomputed with autograd enabled, padded to
``q`` rows so that the backward pass is one small batched solve.
"""

from __future__ import annotations

import functools
import itertools

import torch

from ._linalg import norm, solve_small, sum_last

# Relative KKT tolerance for accepting a candidate (primal and dual feasibility).
KKT_TOL = {torch.float32: 1e-4, torch.float64: 1e-9}
# A candidate set is rejected when the Hadamard ratio det(M_S) / prod(diag(M_S)) of its reduced
# KKT matrix M_S = A_S H⁻¹ A_Sᵀ falls below this (parallel, duplicate or dependent rows).
# For two rows the ratio is sin² of their angle in the H⁻¹ metric.
HADAMARD_TOL = {torch.float32: 1e-6, torch.float64: 1e-12}


@functools.cache
def candidate_sets(
    m: int, q: int, device: torch.device
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    """All row subsets of size ``<= min(q, m)``, in order of size.

    Args:
        m: number of constraint rows.
        q: number of decision variables.
        device: where the index tensors live.

    Returns:
        ``(by_size, index, mask)``: ``by_size[k]`` is a ``(C_k, k)`` long tensor of the subsets of
        size ``k``; ``index`` ``(C, q)`` and ``mask`` ``(C, q)`` list all ``C = sum_k C_k``
        subsets padded to ``q`` entries (padding index 0, mask False), in the same order.
    """
    by_size, rows = [], []
    for k in range(min(q, m) + 1):
        sets = list(itertools.combinations(range(m), k))
        by_size.append(torch.tensor(sets, dtype=torch.long, device=device).reshape(len(sets), k))
        rows.extend(s + (-1,) * (q - k) for s in sets)
    padded = torch.tensor(rows, dtype=torch.long, device=device).reshape(len(rows), q)
    mask = padded >= 0
    return tuple(by_size), padded.clamp(min=0), mask


@torch.no_grad()
def select_active_set(
    H_inv: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    H_norm: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Find the optimal active set of each QP in a batch by enumeration.

    Args:
        H_inv: ``(N, q, q)`` inverse Hessian, or ``None`` for the identity.
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.
        H_norm: ``(N,)`` a norm of ``H`` (scales the dual tolerance).

    Returns:
        ``(choice (N,), found (N,))``: index of the chosen set in ``candidate_sets(m, q)`` and
        whether a KKT point was found (False: infeasible or numerically unresolved; ``choice``
        is then 0, the empty set).
    """
    n, m, q = A.shape
    if m == 0:
        return A.new_zeros(n, dtype=torch.long), A.new_ones(n, dtype=torch.bool)
    tol = KKT_TOL[A.dtype]
    tiny = torch.finfo(A.dtype).tiny

    # Unit-norm rows make every tolerance below relative; zero rows (0 <= b) are kept out of
    # all candidate sets and checked on their own.
    norms = norm(A)
    zero = norms <= tiny
    inv = torch.where(zero, torch.zeros_like(norms), 1.0 / norms.clamp(min=tiny))
    A_hat, b_hat = A * inv[..., None], b * inv
    b_scale = b.abs().amax(-1, keepdim=True)
    zero_ok = (~zero | (b >= -tol * b_scale)).all(-1)

    if H_inv is None:
        G, u0 = A_hat.mT, -F
    else:
        G = H_inv @ A_hat.mT
        u0 = -(H_inv @ F[..., None])[..., 0]
    M = A_hat @ G  # (N, m, m)
    r = (A_hat @ u0[..., None])[..., 0] - b_hat  # Â u0 - b̂

    # All candidate sets at once, padded to k = min(q, m) rows: padding rows get λ = 0 through
    # a unit diagonal in M_S (the Hadamard ratio is unaffected).
    _, index, mask = candidate_sets(m, q, A.device)
    k = min(q, m)
    index, w = index[:, :k], mask[:, :k].to(A.dtype)  # (C, k)
    c = index.shape[0]
    pairs = (index[:, :, None] * m + index[:, None, :]).flatten()
    M_s = M.reshape(n, m * m).index_select(1, pairs).view(n, c, k, k)
    M_s = M_s * (w[:, :, None] * w[:, None, :]) + torch.diag_embed(1 - w)
    r_s = r.index_select(1, index.flatten()).view(n, c, k) * w
    lam, ratio = solve_small(M_s, r_s)  # (N, C, k)
    Gt = G.mT  # (N, m, q): row j is H⁻¹ â_j
    u, slack = u0[:, None, :], r[:, None, :]  # (N, C, q), (N, C, m)
    for t in range(k):  # u = u0 - H⁻¹Â_Sᵀλ, slack = Âu - b̂ = r - M_{:,S} λ
        lam_t = lam[..., t, None]
        u = u - Gt.index_select(1, index[:, t]) * lam_t
        slack = slack - M.index_select(1, index[:, t]) * lam_t
    obj = 0.5 * sum_last(lam * r_s)  # objective minus its unconstrained value
    has_zero = (zero.index_select(1, index.flatten()).view(n, c, k) & (w > 0)).any(-1)
    u_norm = norm(u)  # (N, C)
    primal = (slack.clamp(min=0) / (b_hat.abs()[:, None, :] + u_norm[..., None] + tiny)).amax(-1)
    dual_scale = norm(F)[:, None] + H_norm[:, None] * u_norm + tiny
    dual = (-lam).clamp(min=0).amax(-1) / dual_scale
    # NaN errors (singular sets) compare False
    good = (ratio >= HADAMARD_TOL[A.dtype]) & ~has_zero & (torch.maximum(primal, dual) <= tol)
    best_obj, choice = torch.where(good, obj, torch.inf).min(-1)
    found = torch.isfinite(best_obj) & zero_ok
    return torch.where(found, choice, 0), found


def solve_active_set(
    H_inv: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    index: torch.Tensor,
    mask: torch.Tensor,
) -> torch.Tensor:
    """Differentiable closed-form solution of the equality-constrained QP ``A_S u = b_S``.

    Args:
        H_inv: ``(N, q, q)`` inverse Hessian or ``None`` (identity).
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.
        index: ``(N, q)`` active rows, padded.
        mask: ``(N, q)`` which entries of ``index`` are real.

    Returns:
        ``u`` ``(N, q)``.
    """
    n, m, q = A.shape
    u0 = -F if H_inv is None else -(H_inv @ F[..., None])[..., 0]
    if m == 0:
        return u0
    w = mask.to(A.dtype)
    A_s = A.gather(1, index[..., None].expand(n, q, q)) * w[..., None]  # (N, q, q), rows of S
    b_s = b.gather(1, index) * w
    G_s = A_s.mT if H_inv is None else H_inv @ A_s.mT  # H⁻¹ A_Sᵀ
    # Padding rows are zero; a unit diagonal there keeps M_S invertible and λ_pad = 0.
    M_s = A_s @ G_s + torch.diag_embed(1.0 - w)
    r_s = (A_s @ u0[..., None])[..., 0] - b_s
    lam, _ = solve_small(M_s, r_s)
    return u0 - (G_s @ lam[..., None])[..., 0]
