"""Exact batched QP by active-set enumeration, for the small QPs of CBF layers.

For ``min ½uᵀHu + Fᵀu  s.t.  Au <= b`` with ``H`` positive definite, the optimum satisfies the
KKT conditions with a multiplier supported on a linearly independent set ``S`` of at most ``q``
active rows. For each candidate ``S`` the equality-constrained KKT system has the closed form

    u0 = -H⁻¹F,   λ_S = (A_S H⁻¹ A_Sᵀ)⁻¹ (A_S u0 - b_S),   u = u0 - H⁻¹ A_Sᵀ λ_S,

and ``S`` is optimal iff ``u`` is primal feasible (``Au <= b``) and dual feasible (``λ_S >= 0``).
Every candidate is scored for the whole batch with tensor ops (one step per candidate *size*);
the selected set, padded to ``q`` rows, gives ``u``. :class:`ExplicitQP` does both in one
autograd node whose backward pass differentiates the KKT system of the selected set in closed
form. Internally the batch is the last (contiguous) dimension, so every op runs over long
contiguous rows instead of ``q``- or ``m``-sized inner loops.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import torch

from . import _native
from ._check import first_derivatives_only
from ._linalg import dot, solve_leading

# Relative KKT tolerance for accepting a candidate (primal and dual feasibility).
KKT_TOL = {torch.float32: 1e-4, torch.float64: 1e-9}
# Relative tolerance of A u <= b at the (refined) solution of the selected set: much tighter
# than KKT_TOL, which must absorb the unrefined round-off of ill-conditioned candidates; a set
# chosen among near-ties (its u off by ~1e-7 along a narrow wedge) violates rows by ~1e-12.
PRIMAL_TOL = {torch.float32: 1e-5, torch.float64: 1e-13}
# A candidate set is rejected when the Hadamard ratio det(M_S) / prod(diag(M_S)) of its reduced
# KKT matrix M_S = A_S H⁻¹ A_Sᵀ falls below this (parallel, duplicate or dependent rows).
# For two rows the ratio is sin² of their angle in the H⁻¹ metric.
HADAMARD_TOL = {torch.float32: 1e-6, torch.float64: 1e-12}


@functools.cache
def candidate_table(m: int, q: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The candidate active sets in the order :func:`select_active_set` scores them.

    Order: the empty set, then the subsets of size ``1 ... min(q, m)``, each size in
    lexicographic order.

    Args:
        m: number of constraint rows.
        q: number of decision variables.
        device: where the tensors live.

    Returns:
        ``(index (C, k), mask (C, k))`` with ``k = min(q, m)``: the rows of each candidate
        padded to ``k`` entries (padding index 0, mask False).
    """
    k = min(q, m)
    rows: list[tuple[int, ...]] = []
    for size in range(k + 1):
        rows += list(itertools.combinations(range(m), size))
    padded = torch.tensor([s + (-1,) * (k - len(s)) for s in rows], dtype=torch.long,
                          device="cpu")
    padded = padded.reshape(len(rows), k).to(device)
    return padded.clamp(min=0), padded >= 0


@functools.cache
def _subsets(m: int, k: int, device: torch.device) -> torch.Tensor:
    """``(C(m, k), k)`` long tensor of the row subsets of size ``k``, lexicographic."""
    sets = list(itertools.combinations(range(m), k))
    return torch.tensor(sets, dtype=torch.long, device=device).reshape(len(sets), k)


def select_active_set(
    A: torch.Tensor,
    AH: torch.Tensor,
    F: torch.Tensor,
    u0: torch.Tensor,
    b: torch.Tensor,
    q: int,
    check_primal: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Find the optimal active set of each QP in a batch by enumeration (batch last).

    The problem is scored in the metric of ``H`` (``v = Lᵀu`` with ``H = LLᵀ``, where the QP is
    the projection of ``v0 = -L⁻¹F`` onto ``{Ãv <= b̃}`` with unit rows ``ã_j``). Only the Gram
    matrix ``M = ÃÃᵀ`` (unit diagonal) and the residuals ``r = Ãv0 - b̃`` are needed:

        λ_S = M_SS⁻¹ r_S,   slack = Ãv_S - b̃ = r - M_{:,S} λ_S,   obj = ½ λ_S·r_S = ½|v_S - v0|².

    ``obj`` is also the dual function at ``λ_S`` (``g(λ) = λ·r - ½λᵀMλ``), so by weak duality
    every dual feasible set (``λ_S >= 0``) has ``obj <= obj*`` and every primal feasible one
    ``obj >= obj*``. With ``check_primal=False`` the set of largest ``obj`` among the dual feasible
    ones is returned (no slacks needed; the optimum when the QP is feasible, which the caller
    must verify on ``u``); with ``check_primal=True`` the set of smallest ``obj`` among the KKT
    points (primal and dual feasible), which is robust to near-ties and detects infeasibility.
    Sets of size 1 and 2 use closed forms over all rows / pairs at once; larger sets
    (``q >= 3``) are gathered.

    Args:
        A: ``(m, q, N)`` constraint rows.
        AH: ``(m, q, N)`` rows ``H⁻¹a_j``.
        F: ``(q, N)``.
        u0: ``(q, N)`` unconstrained optimum ``-H⁻¹F``.
        b: ``(m, N)``.
        q: number of decision variables.
        check_primal: also require primal feasibility (see above).

    Returns:
        ``(choice (N,), found (N,))``: index of the chosen set in :func:`candidate_table` and,
        with ``check_primal``, whether a KKT point was found (False: infeasible or numerically
        unresolved; ``choice`` is then 0, the empty set); without it ``found`` is all True.
    """
    m, n = b.shape
    if m == 0:
        return b.new_zeros(n, dtype=torch.long), b.new_ones(n, dtype=torch.bool)
    tiny = torch.finfo(A.dtype).tiny
    d = dot(A, AH, 1)  # |a_j|² in the H⁻¹ metric, (m, N)
    zero = d <= tiny
    s = d.clamp(min=tiny).rsqrt_().masked_fill_(zero, 0.0)
    M = dot(AH[:, None], A, 2).mul_(s[:, None] * s)  # (m, m, N), unit diagonal
    r = dot(A, u0, 1).sub_(b).mul_(s)
    if check_primal:
        return _select_kkt(F, u0, b, q, zero, s, M, r)
    return _select_dual(q, zero, M, r), torch.ones_like(zero[0])


def _pairs(m: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs ``j < k``: flat indices ``j * m + k`` ``(P,)`` and ``cat(j, k)`` ``(2P,)``."""
    j, k = _subsets(m, 2, device).unbind(-1)
    return j * m + k, torch.cat((j, k))


def _select_dual(q: int, zero: torch.Tensor, M: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Set of largest ``obj`` among the dual feasible ones, ``(N,)`` (scores are ``2 obj``)."""
    m, n = r.shape
    # Zero tolerance would do (the caller verifies u); this one avoids spurious rejections.
    neg_tol = r.abs().amax(0).mul_(-KKT_TOL[r.dtype])
    r = r.masked_fill(zero, -torch.inf)  # a zero row is never in the chosen set
    k = min(q, m)
    sizes = [math.comb(m, size) for size in range(k + 1)]
    scores = r.new_empty(sum(sizes), n)  # one row per candidate, in candidate_table order
    scores[0] = 0.0
    single = scores[1 : m + 1]
    torch.mul(r, r, out=single).masked_fill_(r < neg_tol, -torch.inf)  # λ_j = r_j
    first = m + 1
    if k >= 2:
        # Pairs by Cramer's rule: λ_j = (r_j - c r_k) / det, det = 1 - c² with c = M_jk the
        # Hadamard ratio of M_SS (sin² of the angle between the rows); 2 obj = λ·r_S.
        flat, both = _pairs(m, r.device)
        c = M.flatten(0, 1).index_select(0, flat)  # (P, N)
        r_j, r_k = r.index_select(0, both).chunk(2)
        det = 1 - c * c
        n_j = torch.addcmul(r_j, c, r_k, value=-1)
        n_k = torch.addcmul(r_k, c, r_j, value=-1)
        good = (torch.minimum(n_j, n_k) >= neg_tol) & (det >= HADAMARD_TOL[r.dtype])
        pair = scores[first : first + sizes[2]]
        torch.addcmul(n_j * r_j, n_k, r_k, out=pair).div_(det).masked_fill_(~good, -torch.inf)
        first += sizes[2]
    for size in range(3, k + 1):
        lam, ratio, r_s = _solve_sets(M, r, _subsets(m, size, r.device))
        good = ((lam >= neg_tol).all(0)) & (ratio >= HADAMARD_TOL[r.dtype])
        block = scores[first : first + sizes[size]]
        torch.sum(lam * r_s, 0, out=block).masked_fill_(~good, -torch.inf)
        first += sizes[size]
    return scores.max(0).indices  # (max(0) is much faster than argmax(0) on CPU)


def _select_kkt(
    F: torch.Tensor,
    u0: torch.Tensor,
    b: torch.Tensor,
    q: int,
    zero: torch.Tensor,
    s: torch.Tensor,
    M: torch.Tensor,
    r: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Set of smallest ``obj`` among the KKT points and whether there is one, ``(N,)`` each."""
    m, n = r.shape
    tol = KKT_TOL[r.dtype]
    tiny = torch.finfo(r.dtype).tiny
    # Scale of the rounding errors of r, slack and λ: |v0| + max|b̃| (+ Σ|λ_S| per set below),
    # with |v0|² = u0ᵀHu0 = -F·u0.
    scale = dot(F, u0, 0).neg_().clamp_(min=0).sqrt_()
    scale = scale.add_((b * s).abs_().amax(0)).add_(tiny)
    # A zero row (0 <= b, checked separately) gets r_j = -(2 scale + 1): deep inside for every
    # other candidate, and any set containing it has λ_j << 0, so it is never selected.
    r = torch.where(zero, -(2 * scale + 1), r)

    scores = [torch.where(r.amax(0, keepdim=True) <= tol * scale, 0.0, torch.inf)]
    # Size 1: λ_j = r_j, slack[j, i] = r_i - M_ji r_j.
    err = torch.maximum(torch.addcmul(r, M, r[:, None], value=-1).amax(1), -r)
    good = err <= (r.abs() + scale).mul_(tol)
    scores.append(torch.where(good, 0.5 * r * r, torch.inf))
    if min(q, m) >= 2:
        j, k = _subsets(m, 2, r.device).unbind(-1)
        c = M.flatten(0, 1).index_select(0, j * m + k)  # (P, N)
        r_j, r_k = r.index_select(0, j), r.index_select(0, k)
        det = 1 - c * c
        lam_j = torch.addcmul(r_j, c, r_k, value=-1).div_(det)
        lam_k = torch.addcmul(r_k, c, r_j, value=-1).div_(det)
        slack = torch.addcmul(r, M.index_select(0, j), lam_j[:, None], value=-1)  # (P, m, N)
        slack.addcmul_(M.index_select(0, k), lam_k[:, None], value=-1)
        err = torch.maximum(slack.amax(1), torch.minimum(lam_j, lam_k).neg_())
        bound = (lam_j.abs() + lam_k.abs()).add_(scale).mul_(tol)
        good = (err <= bound) & (det >= HADAMARD_TOL[r.dtype])
        obj = torch.addcmul(lam_j * r_j, lam_k, r_k).mul_(0.5)
        scores.append(torch.where(good, obj, torch.inf))
    for size in range(3, min(q, m) + 1):
        sets = _subsets(m, size, r.device)
        lam, ratio, r_s = _solve_sets(M, r, sets)
        slack = r
        for t in range(size):
            slack = slack - M[sets[:, t]] * lam[t, :, None]  # (C, m, N)
        err = torch.maximum(slack.amax(1), (-lam).amax(0))
        good = (err <= tol * (scale + lam.abs().sum(0))) & (ratio >= HADAMARD_TOL[r.dtype])
        scores.append(torch.where(good, 0.5 * (lam * r_s).sum(0), torch.inf))
    best, choice = torch.cat(scores).min(0)
    zero_ok = (~zero | (b >= 0)).all(0)  # 0 <= b_j, row by row
    found = torch.isfinite(best) & zero_ok
    return torch.where(found, choice, 0), found


def _solve_sets(
    M: torch.Tensor, r: torch.Tensor, sets: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``λ (k, C, N)``, Hadamard ratio ``(C, N)`` and ``r_S (k, C, N)`` of ``sets (C, k)``."""
    M_s = M[sets[:, :, None], sets[:, None, :]].movedim(0, 2)  # (k, k, C, N)
    r_s = r[sets].movedim(0, 1)  # (k, C, N)
    lam, ratio = solve_leading(M_s, r_s)
    return lam, ratio, r_s


def _primal_ok(
    A: torch.Tensor, b: torch.Tensor, u: torch.Tensor, u0: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Primal feasibility of ``u`` and its number of binding rows, ``(N,)`` each (batch last).

    Row ``j`` holds when ``(Au - b)_j <= tol (|b_j| + |a_j| (|u| + |u0|))``: the scale of the
    rounding errors of row ``j`` alone (``u`` is computed from ``u0``, whose norm keeps the scale
    from vanishing when ``b ≈ 0`` and ``u ≈ 0``). It binds when ``(Au - b)_j`` is above minus
    that bound (a zero row, whose bound is 0, never binds).
    """
    slack = dot(A, u, 1).sub_(b)
    size = dot(u, u, 0).sqrt_().add_(dot(u0, u0, 0).sqrt_())
    scale = dot(A, A, 1).sqrt_().mul_(size).add_(b.abs()).mul_(PRIMAL_TOL[u.dtype])
    # (a float max: bool reductions over the leading dimension are slow on CPU)
    ok = (slack - scale).amax(0) <= 0 if len(slack) else slack.new_ones(slack.shape[1:]).bool()
    return ok, (slack > scale.neg_()).sum(0)  # (zero rows never bind)


@functools.cache
def _small_tables(m: int, k: int, device: torch.device) -> dict[str, torch.Tensor]:
    """Index tables of :func:`_forward_small` for ``m`` rows and sets of at most ``k <= 2``.

    Rows are laid out as ``0 ... m-1`` (constraints), ``m`` (a zero padding row with ``b = 0``)
    and ``m + 1`` (the linear cost ``F``); ``K[j, l]`` sits at flat index ``j * (m + 2) + l``.
    Every candidate is a pair ``(j, l)`` of rows, padded with row ``m``, in
    :func:`candidate_table` order (empty set, singles, pairs).
    """
    sets = [(m, m)] + [(j, m) for j in range(m)]
    if k >= 2:
        sets += list(itertools.combinations(range(m), 2))
    pairs = torch.tensor(sets, dtype=torch.long, device="cpu").reshape(len(sets), 2)
    rows, w = torch.arange(m + 1, device="cpu"), m + 2
    # One gather of K: the diagonal |a_j|² (0 on the padding row), a_j·H⁻¹F and K[j, l] of
    # every candidate (0 with the padding row).
    gram = torch.cat((rows * (w + 1), rows * w + m + 1, pairs[:, 0] * w + pairs[:, 1]))
    return {
        "pairs": pairs.to(device),  # (C, 2)
        "both": pairs.mT.flatten().to(device),  # (2C,): first rows, then second rows
        "gram": gram.to(device),  # (2(m + 1) + C,)
        "second": torch.tensor([[0], [len(sets)]], device=device),  # (2, 1), see _forward_small
        "size": (pairs < m).sum(-1).to(device),  # (C,) rows in the set
    }


# Stand-ins for infinity in _forward_small's arithmetic masks: _BIG² / (HADAMARD_TOL / 2)
# stays finite (no NaN from inf - inf or 0 * inf), and _HUGE exceeds any such score.
_BIG = 1e140
_HUGE = 1e300


def _forward_small(
    H_t: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor, k: int,
    zero_rows: bool = True,
) -> tuple[torch.Tensor, ...]:
    """The dual selection and closed-form solve for sets of at most ``k <= 2`` rows (batch last).

    The same selection as :func:`select_active_set` without ``check_primal`` (same scores, same
    candidate order) and the same solve, refinement and verification as :class:`ExplicitQP`,
    written over one Gram matrix ``K = Z H⁻¹ Zᵀ`` of the rows ``Z = (A; 0; F)`` so that a call
    is a few dozen tensor operations whatever ``m``: ``K_jj = |a_j|²``, ``K_jl`` (metric
    ``H⁻¹``) and ``-K_{j,F} = a_j·u0`` are entries of it, and every candidate is a pair of rows
    padded with the zero row (``r = 0``, ``c = 0``: the pair formulas give the singles' and
    the empty set's scores exactly). The selected set's multipliers are read from the
    candidates' closed forms (``λ̃ = M̃⁻¹ r̃`` of the unit rows, ``λ_j = λ̃_j / |a_j|``), then
    refined once.

    ``zero_rows=False`` promises that no row of ``A`` is zero (``check_inputs`` knows), which
    skips their masking: a zero row's ``1 / |a_j|`` is then huge but finite, and the padding
    row's is multiplied only by exact zeros.

    Returns:
        ``(u (q, N), found (N,), saved)`` with ``saved`` the tensors of the backward pass.
    """
    n, m, q = A.shape
    tab = _small_tables(m, k, A.device)
    num = len(tab["size"])  # candidates C
    tiny = torch.finfo(A.dtype).tiny
    Z = torch.cat((A.permute(1, 2, 0), A.new_zeros(1, q, n), F.mT[None]), 0)  # (m + 2, q, N)
    G = Z if H_t is None else dot(Z[:, :, None], H_t, 1)  # rows H⁻¹z_j
    X = dot(G[:, None], Z, 2).view((m + 2) ** 2, n).index_select(0, tab["gram"])
    d, e, c = X[: m + 1], X[m + 1 : 2 * m + 2], X[2 * m + 2 :]  # (m + 1, N) x 2, (C, N)
    u0 = G[m + 1].neg()
    b_t = b.new_zeros(m + 1, n)
    b_t[:m] = b.mT  # (m + 1, N), b = 0 on the padding row
    # selection in the metric of H (see select_active_set): unit rows, r = Ãv0 - b̃
    s = d.clamp(min=tiny).rsqrt_()  # 1 / |a_j|
    if zero_rows:
        # (masked_fill and where are slow per element on CPU: masks are arithmetic here)
        nonzero = (d - tiny).clamp_(min=0).sign_()  # 1.0 where d > tiny (0 on zero rows)
        s.mul_(nonzero)
    r = (e + b_t).mul_(s).neg_()  # (a_j·u0 - b_j) / |a_j|
    neg_tol = r.abs().amax(0).mul_(-KKT_TOL[r.dtype])
    if zero_rows:
        # A zero row is never in the chosen set: r_j = -_BIG makes every set with it dual
        # infeasible (with s_j = 0 its c is 0, so the other row's formula is unaffected).
        r[:m].add_(nonzero[:m].sub_(1), alpha=_BIG)
    r_p = r.index_select(0, tab["both"]).view(2, num, n)  # r of each set's two rows
    s_p = s.index_select(0, tab["both"]).view(2, num, n)
    c = c.mul_(s_p[0]).mul_(s_p[1])  # (C, N) cosines of the rows, 0 with the padding row
    det = 1 - c * c
    # λ̃ det of both rows of every set by Cramer's rule, (2, C, N)
    lam_det = torch.addcmul(r_p, c, r_p.flip(0), value=-1)
    bad = (lam_det.amin(0) < neg_tol) | (det < HADAMARD_TOL[r.dtype])
    # Scores of rejected sets are finite (|r| <= _BIG, det clamped) and pushed below every
    # accepted one (>= 0 up to round-off; the empty set always scores 0).
    det = det.clamp_(min=0.5 * HADAMARD_TOL[r.dtype])
    score = torch.addcmul(lam_det[0] * r_p[0], lam_det[1], r_p[1]).div_(det)
    score = score.sub_(bad.to(r.dtype), alpha=_HUGE)
    choice = score.max(0).indices  # (max(0) is much faster than argmax(0) on CPU)

    idx = tab["pairs"].index_select(0, choice).mT  # (2, N), padding row m
    c_s, det_s = c.gather(0, choice[None]), det.gather(0, choice[None])  # (1, N)
    s_s = s.gather(0, idx)  # (2, N); on the padding row it only multiplies exact zeros
    lam = lam_det.view(2 * num, n).gather(0, choice[None] + tab["second"])
    lam = lam.div_(det_s).mul_(s_s)  # (2, N) multipliers of the rows a_j
    rows = idx[:, None].expand(2, q, n)
    A_s, G_s = Z.gather(0, rows), G.gather(0, rows)  # padding rows 0
    u = u0 - dot(G_s, lam[:, None], 0)  # (q, N)
    # One step of iterative refinement (see ExplicitQP.forward), in the unit rows.
    res = dot(A_s, u, 1).sub_(b_t.gather(0, idx)).mul_(s_s)
    step = torch.addcmul(res, c_s, res.flip(0), value=-1).div_(det_s).mul_(s_s)
    u = u.sub_(dot(G_s, step[:, None], 0))
    lam = lam.add_(step)
    # primal feasibility row by row (as _primal_ok)
    A_t, b_r = Z[:m], b_t[:m]
    slack = dot(A_t, u, 1).sub_(b_r)
    uu = torch.stack((u, u0), 1)  # (q, 2, N)
    size = dot(uu, uu, 0).sqrt_().sum(0)  # |u| + |u0|
    scale = torch.addcmul(b_r.abs(), dot(A_t, A_t, 1).sqrt_(), size)
    scale = scale.mul_(PRIMAL_TOL[u.dtype])
    found = (slack - scale).amax(0) <= 0
    # a binding row outside the set: a near-tie (see ExplicitQP.forward)
    binding = (slack > scale.neg_()).sum(0)
    found = found & (binding <= tab["size"].index_select(0, choice))
    return u, found, (G_s, s_s, c_s, det_s, lam, u, idx)


class ExplicitQP(torch.autograd.Function):
    """Selection and closed-form solve of the QPs, as one autograd node.

    ``forward(H, F, A, b, H_inv, check_primal, zero_rows=True, native=False)
    -> (u (N, q), found (N,))`` with batch-first inputs ``H (N, q, q)`` or ``None``,
    ``F (N, q)``, ``A (N, m, q)``, ``b (N, m)`` and the detached ``H_inv`` (or ``None``);
    ``zero_rows=False`` promises that ``A`` has no zero row (see :func:`_forward_small`);
    ``native=True`` (``q <= 2``, ``m >= 1``, plain CPU float64 tensors in eager mode, as
    ``check_inputs`` decides) runs the same computation compiled, forward and backward, unless
    ``check_primal`` (see ``_native.py``). ``found`` requires ``u`` primal feasible to
    ``PRIMAL_TOL`` per row; without ``check_primal`` also that no row outside the selected set
    binds (a near-tie the dual scores may have resolved wrongly), with it that a KKT point was
    found (see :func:`select_active_set`).

    Backward differentiates the KKT system of the selected set ``S`` (as OptNet): with
    ``g = ∂L/∂u``, solve ``[[H, A_Sᵀ], [A_S, 0]] [a; w] = [g; 0]``, i.e.
    ``w = M_S⁻¹ A_S H⁻¹ g``, ``a = H⁻¹(g - A_Sᵀ w)``; then ``∂L/∂F = -a``, ``∂L/∂b_S = w``,
    ``∂L/∂A_S = -λ aᵀ - w uᵀ`` and ``∂L/∂H = -½(a uᵀ + u aᵀ)``. First derivatives only: a
    second one raises (see :func:`~abnet.qp._check.first_derivatives_only`).
    """

    @staticmethod
    def forward(  # noqa: D102
        ctx: Any,
        H: torch.Tensor | None,
        F: torch.Tensor,
        A: torch.Tensor,
        b: torch.Tensor,
        H_inv: torch.Tensor | None,
        check_primal: bool,
        zero_rows: bool = True,
        native: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n, m, q = A.shape
        ctx.inputs = () if torch.compiler.is_compiling() else (H, F, A, b)
        ctx.native = native and not check_primal
        if ctx.native:  # the same computation as below, compiled (see _native.py)
            tolerances = (KKT_TOL[A.dtype], PRIMAL_TOL[A.dtype], HADAMARD_TOL[A.dtype])
            u, found, *saved = _native.forward(H_inv, F, A, b, zero_rows, tolerances)
            ctx.save_for_backward(H_inv, A, u, *saved)
            ctx.mark_non_differentiable(found)
            return u, found
        H_t = None if H_inv is None else H_inv.permute(1, 2, 0).contiguous()
        # Sets of at most two rows without check_primal (CBF layers): the same selection and
        # solve in far fewer tensor operations.
        ctx.small, ctx.m = not check_primal and m >= 2 and min(q, m) <= 2, m
        if ctx.small:
            u, found, saved = _forward_small(H_t, F, A, b, min(q, m), zero_rows)
            ctx.save_for_backward(H_t, *saved)
            ctx.mark_non_differentiable(found)
            return u.mT.contiguous(), found
        A_t, F_t, b_t = A.permute(1, 2, 0).contiguous(), F.mT.contiguous(), b.mT.contiguous()
        if H_inv is None:
            AH, u0 = A_t, -F_t
        else:
            AH = dot(A_t[:, :, None], H_t, 1)  # rows H⁻¹a_j (H symmetric), (m, q, N)
            u0 = dot(H_t, F_t, 1).neg_()
        if m == 1:
            # One row: the optimum is u0 projected onto the half-space, λ = max(r, 0) / |a|²
            # (metric H⁻¹); no enumeration, and a scalar M_S needs no refinement.
            tiny = torch.finfo(A.dtype).tiny
            d = dot(A_t, AH, 1)  # (1, N)
            r = dot(A_t, u0, 1).sub_(b_t)
            w = ((r > 0) & (d > tiny)).to(A.dtype)
            M_s = torch.addcmul(1 - w, d, w)[None]  # (1, 1, N): d where active, else 1
            lam = r.mul_(w).div_(M_s[0])
            A_s, G_s = A_t * w[:, None], AH * w[:, None]
            u = u0 - G_s[0] * lam
            # Infeasible only when a = 0 and b < 0; the tolerance test below decides.
            found, _ = _primal_ok(A_t, b_t, u, u0)
            idx = torch.zeros_like(b_t, dtype=torch.long)
        else:
            choice, found = select_active_set(A_t, AH, F_t, u0, b_t, q, check_primal)

            index, mask = candidate_table(m, q, A.device)
            idx = index.index_select(0, choice).mT  # (k, N)
            w = mask.index_select(0, choice).mT.to(A.dtype)
            k = idx.shape[0]
            rows = idx[:, None].expand(k, q, n)
            A_s = A_t.gather(0, rows).mul_(w[:, None])  # (k, q, N), padding rows 0
            G_s = AH.gather(0, rows).mul_(w[:, None])  # H⁻¹ A_Sᵀ
            # A unit diagonal on padding rows keeps M_S invertible with λ_pad = 0.
            M_s = dot(A_s[:, None], G_s, 2)  # (k, k, N)
            M_s.diagonal(0, 0, 1).add_(1 - w.mT)
            b_s = b_t.gather(0, idx).mul_(w)
            lam, _ = solve_leading(M_s, dot(A_s, u0, 1).sub_(b_s))
            u = u0 - dot(G_s, lam[:, None], 0)  # (q, N)
            # One step of iterative refinement on the active rows: with nearly parallel rows in
            # the H⁻¹ metric (ill-conditioned M_S) the closed form loses digits; the residual
            # A_S u - b_S is computed accurately, so one correction restores them.
            step, _ = solve_leading(M_s, dot(A_s, u, 1).sub_(b_s))
            u = u.sub_(dot(G_s, step[:, None], 0))
            lam = lam.add_(step)
            # (the KKT selection's tolerances grow with |λ|: its u is checked too)
            ok, binding = _primal_ok(A_t, b_t, u, u0)
            if check_primal:
                found = ok & found
            else:
                # A binding row outside the set: a near-tie that the dual scores may have
                # resolved wrongly (e.g. the optimal set was rejected as nearly dependent);
                # the KKT selection decides those.
                found = ok & (binding <= w.sum(0))
        ctx.save_for_backward(H_t, A_s, G_s, M_s, lam, u, idx)
        ctx.m = m
        ctx.mark_non_differentiable(found)
        return u.mT.contiguous(), found

    @staticmethod
    @first_derivatives_only
    def backward(ctx: Any, grad_u: torch.Tensor, _: Any) -> tuple[Any, ...]:  # noqa: D102
        if ctx.native:
            need = ctx.needs_input_grad
            grads = _native.backward(*ctx.saved_tensors, grad_u, need[0])
            return (*(g if ok else None for g, ok in zip(grads, need, strict=False)), None,
                    None, None, None)
        if ctx.small:
            return _backward_small(ctx, grad_u)
        H_t, _, G_s, M_s, lam, u, idx = ctx.saved_tensors
        g = grad_u.mT  # (q, N)
        w, _ = solve_leading(M_s, dot(G_s, g, 1))  # (k, N); 0 on padding rows
        return _input_grads(ctx, g, H_t, G_s, w, lam, u, idx, ctx.m)


def _backward_small(ctx: Any, grad_u: torch.Tensor) -> tuple[Any, ...]:
    """:meth:`ExplicitQP.backward` of :func:`_forward_small` (sets padded with row ``m``)."""
    H_t, G_s, s_s, c_s, det_s, lam, u, idx = ctx.saved_tensors
    g = grad_u.mT  # (q, N)
    x = dot(G_s, g, 1).mul_(s_s)  # in the unit rows of the set
    w = torch.addcmul(x, c_s, x.flip(0), value=-1).div_(det_s).mul_(s_s)  # 0 on padding rows
    return _input_grads(ctx, g, H_t, G_s, w, lam, u, idx, ctx.m + 1)


def _input_grads(ctx: Any, g: torch.Tensor, H_t: torch.Tensor | None, G_s: torch.Tensor,
                 w: torch.Tensor, lam: torch.Tensor, u: torch.Tensor, idx: torch.Tensor,
                 rows: int) -> tuple[Any, ...]:
    """Gradients of ``(H, F, A, b)`` from the active-set solve of a backward pass.

    ``g`` ``(q, N)`` is the output gradient, ``w`` ``(k, N)`` the solved multiplier
    directions of the ``k`` selected rows ``idx`` ``(k, N)`` (indices into ``rows`` slots;
    ``rows > m`` holds the padding slot of the small path, dropped here).
    """
    q, n = u.shape
    k, m = idx.shape[0], ctx.m
    Hg = g if H_t is None else dot(H_t, g, 1)
    a = Hg - dot(G_s, w[:, None], 0)  # (q, N)
    grads: list[torch.Tensor | None] = [None] * 8
    if ctx.needs_input_grad[0]:
        grads[0] = (a[:, None] * u).add_(u[:, None] * a).mul_(-0.5).permute(2, 0, 1)
    if ctx.needs_input_grad[1]:
        grads[1] = -a.mT
    if ctx.needs_input_grad[2]:
        g_As = torch.addcmul(lam[:, None] * a, w[:, None], u).neg_()  # (k, q, N)
        g_A = g_As.new_zeros(rows, q, n).scatter_add_(0, idx[:, None].expand(k, q, n), g_As)
        grads[2] = g_A[:m].permute(2, 0, 1)
    if ctx.needs_input_grad[3]:
        grads[3] = w.new_zeros(rows, n).scatter_add_(0, idx, w)[:m].mT
    return tuple(grads)
