"""``graph_qp``: the solver as one traceable graph, for ``torch.export`` and ONNX.

:func:`abnet.qp.solve_qp` selects active sets, tries a second method on missed samples and
solves the least-violation problem of infeasible samples only: data-dependent control flow
that ``torch.export`` and ONNX cannot record. :func:`graph_qp` computes the same optimum
without it: every candidate active set of the QP is solved for the whole batch and the
optimal one is picked with masks, and infeasible samples get the exact optimum of the
least-violation problem by the same enumeration, with the tolerances of the explicit method
(``HADAMARD_TOL``, ``KKT_TOL``) and the interior point's relaxation weight (``RELAX_WEIGHT``).
One row is solved in closed form. Everything is computed in float64.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor

from ._explicit import HADAMARD_TOL, KKT_TOL
from ._interior import RELAX_WEIGHT

__all__ = ["graph_qp"]


def _cholesky(M: Tensor) -> tuple[list[list[Tensor]], Tensor]:
    """Unrolled Cholesky factor of ``M (..., k, k)`` (``k`` small) and its Hadamard ratio.

    Returns:
        ``L`` as nested lists of ``(...)`` tensors (lower triangle) and
        ``det(M) / prod(diag(M))`` ``(...)`` (0 for a singular ``M``, whose factor is then
        finite but meaningless).
    """
    k = M.shape[-1]
    tiny = torch.finfo(M.dtype).tiny
    L: list[list[Tensor]] = [[M[..., 0, 0]] * k for _ in range(k)]
    ratio = torch.ones_like(M[..., 0, 0])
    for j in range(k):
        d = M[..., j, j]
        for t in range(j):
            d = d - L[j][t] * L[j][t]
        diag = M[..., j, j].clamp(min=tiny)
        ratio = ratio * (d / diag).clamp(min=0.0)
        L[j][j] = d.clamp(min=tiny * diag).sqrt()
        for i in range(j + 1, k):
            v = M[..., i, j]
            for t in range(j):
                v = v - L[i][t] * L[j][t]
            L[i][j] = v / L[j][j]
    return L, ratio


def _cholesky_solve(L: list[list[Tensor]], R: Tensor) -> Tensor:
    """``M⁻¹ R`` for ``R (..., k, c)`` from the factor of :func:`_cholesky`."""
    k = len(L)
    y: list[Tensor] = []
    for i in range(k):
        v = R[..., i, :]
        for t in range(i):
            v = v - L[i][t][..., None] * y[t]
        y.append(v / L[i][i][..., None])
    x: list[Tensor] = [y[0]] * k
    for i in reversed(range(k)):
        v = y[i]
        for t in range(i + 1, k):
            v = v - L[t][i][..., None] * x[t]
        x[i] = v / L[i][i][..., None]
    return torch.stack(x, -2)


def _spd_solve(M: Tensor, R: Tensor) -> Tensor:
    """``M⁻¹ R`` for ``M (..., k, k)`` positive definite and ``R (..., k, c)``."""
    L, _ = _cholesky(M)
    return _cholesky_solve(L, R)


def _enumerate(
    H_inv: Tensor | None, F: Tensor, A: Tensor, b: Tensor, independent: Tensor | float | None = None
) -> tuple[Tensor, Tensor]:
    """Exact QP by evaluating every active set of at most ``q`` rows (float64, batch first).

    In the metric of ``H`` with unit rows (``ã_j = a_j / |a_j|_{H⁻¹}``), set ``S`` gives
    ``λ_S = M_SS⁻¹ r_S`` with ``M = ÃH⁻¹Ãᵀ``, ``r = Ãu0 - b̃``, ``u0 = -H⁻¹F``, and
    ``u_S = u0 - H⁻¹Ã_Sᵀλ_S`` (refined once on the rows of ``S``), with objective
    ``obj_S = ½ λ_S·r_S = ½|v_S - v0|²`` (``v = Lᵀu``, ``H = LLᵀ``). A set is a KKT point
    when its rows are independent (Hadamard ratio of ``M_SS`` at least ``HADAMARD_TOL``), its
    slacks ``Ãu_S - b̃`` are below ``KKT_TOL (σ + |v_S - v0|)`` and ``-λ_S`` below
    ``KKT_TOL (σ + Σ|λ_S|)``, ``σ = |v0| + max|b̃|``; the KKT point of smallest objective
    is returned (the optimum is unique, ``H`` being positive definite). The sets of one size
    are evaluated together, so the graph grows with ``q``, not with the number of sets.

    Args:
        H_inv: ``(N, q, q)`` or ``None`` (identity).
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.
        independent: the smallest Hadamard ratio of an independent set, a number or ``(N,)``
            (default ``HADAMARD_TOL``). The least-violation problem needs less: its rows
            ``(a_j, -e_j)`` are dominated by ``a_j`` in the metric ``blockdiag(ρH⁻¹, I)``, so a
            vertex with more than ``q`` rows at their bounds has a ratio ~``1/ρ²`` although
            its rows are independent (measured: 8 of 300 four-row problems missed by up to 6.1
            with ``HADAMARD_TOL``).

    Returns:
        ``u (N, q)`` and ``found (N,)`` (False: no KKT point, the QP is infeasible; ``u`` is
        then ``u0``).
    """
    n_rows, q = A.shape[-2], A.shape[-1]
    tol = KKT_TOL[torch.float64]
    tiny = torch.finfo(torch.float64).tiny
    if independent is None:
        independent = HADAMARD_TOL[torch.float64]
    elif isinstance(independent, Tensor):
        independent = independent[:, None]
    if H_inv is None:
        u0 = -F
        AH = A
    else:
        u0 = -(H_inv @ F[..., None])[..., 0]
        AH = A @ H_inv  # rows (H⁻¹a_j)ᵀ, H symmetric
    d = (A * AH).sum(-1)  # |a_j|² in the H⁻¹ metric, (N, m)
    zero = d <= tiny
    s = torch.where(zero, 0.0, d.clamp(min=tiny).rsqrt())
    G = AH * s[..., None]  # H⁻¹ã_j, (N, m, q)
    A_n = A * s[..., None]  # unit rows ã_j
    M = A_n @ G.mT  # (N, m, m), unit diagonal except zero rows
    bs = b * s
    r = (A_n @ u0[..., None])[..., 0] - bs
    scale = (-(F * u0).sum(-1)).clamp(min=0.0).sqrt() + bs.abs().amax(-1) + tiny
    zero_ok = (~zero | (b >= 0)).all(-1)

    inf = torch.full_like(scale, math.inf)
    objs = [torch.where(r.amax(-1) <= tol * scale, torch.zeros_like(scale), inf)[:, None]]
    us = [u0[:, None]]
    scale = scale[:, None]
    for size in range(1, min(q, n_rows) + 1):
        sets = torch.tensor(list(itertools.combinations(range(n_rows), size)),
                            device=F.device)  # (C, k)
        fac, ratio = _cholesky(M[:, sets[:, :, None], sets[:, None, :]])  # (N, C)
        r_s, G_s, A_s, b_s = r[:, sets], G[:, sets], A_n[:, sets], bs[:, sets]
        lam = _cholesky_solve(fac, r_s[..., None])[..., 0]  # (N, C, k)
        u = u0[:, None] - (G_s * lam[..., None]).sum(-2)  # (N, C, q)
        # one step of iterative refinement on the set's rows (nearly dependent rows lose
        # digits in the closed form; the residual of the rows themselves is accurate)
        res = (A_s @ u[..., None])[..., 0] - b_s
        step = _cholesky_solve(fac, res[..., None])[..., 0]
        u = u - (G_s * step[..., None]).sum(-2)
        lam = lam + step
        slack = (A_n[:, None] @ u[..., None])[..., 0] - bs[:, None]  # (N, C, m)
        obj = 0.5 * (lam * r_s).sum(-1)  # ½|v_S - v0|²
        # slacks are computed from u (rounding ~ |v_S| <= |v0| + |v_S - v0|); the
        # multipliers' rounding grows with their size
        good = slack.amax(-1) <= tol * (scale + (2 * obj).clamp(min=0.0).sqrt())
        good = good & ((-lam).amax(-1) <= tol * (scale + lam.abs().sum(-1)))
        good = good & (ratio >= independent) & ~zero[:, sets].any(-1)
        objs.append(torch.where(good, obj, inf[:, None]))
        us.append(u)
    best, choice = torch.cat(objs, 1).min(1)
    u_all = torch.cat(us, 1)  # (N, C_total, q)
    u = u_all.gather(1, choice[:, None, None].expand(-1, 1, q))[:, 0]
    found = (best < math.inf) & zero_ok
    return torch.where(found[:, None], u, u0), found


def _one_row(
    H_inv: Tensor | None, F: Tensor, a: Tensor, b: Tensor
) -> tuple[Tensor, Tensor]:
    """The QP of a single row ``a (N, q)``, ``b (N,)`` in closed form.

    ``u0 = -H⁻¹F`` where it satisfies the row, else its projection on the row's boundary in
    the metric of ``H``: ``u = u0 - λ H⁻¹a`` with ``λ = max(0, a·u0 - b) / (a H⁻¹ aᵀ)``, the
    KKT point (the optimum is unique, ``H`` being positive definite). Infeasible only for a
    zero row (``a H⁻¹ aᵀ`` at most the smallest normal number) with ``b < 0``; ``u`` is then
    ``u0``. What :func:`_enumerate` finds for one row, without its candidate tests: 17 graph
    operations instead of ~60, and a step of ONNX Runtime is bound by the number of
    operations it runs (BENCHMARKS.md, section 7). It differs from the enumeration by
    rounding, and where ``u0`` violates the row by less than the enumeration's tolerance
    (``KKT_TOL``: it keeps ``u0`` there) by that violation.

    Returns:
        ``u (N, q)`` and ``feasible (N,)``.
    """
    tiny = torch.finfo(torch.float64).tiny
    if H_inv is None:
        u0, g = -F, a
    else:
        u0 = -(H_inv @ F[..., None])[..., 0]
        g = (a[:, None] @ H_inv)[:, 0]  # (H⁻¹a)ᵀ
    d = (a * g).sum(-1)  # a H⁻¹ aᵀ
    zero = d <= tiny
    violation = ((a * u0).sum(-1) - b).clamp(min=0.0)
    lam = torch.where(zero, 0.0, violation / d.clamp(min=tiny))
    return u0 - g * lam[:, None], ~zero | (b >= 0)


def graph_qp(
    H: Tensor | None, F: Tensor, A: Tensor, b: Tensor
) -> tuple[Tensor, Tensor]:
    """``solve_qp(H, F, A, b, on_infeasible="relax")`` without data-dependent control flow.

    The same QP ``argmin ½uᵀHu + Fᵀu s.t. Au <= b`` and, where it is infeasible, the same
    least-violation control ``min ½uᵀHu + Fᵀu + ρ(1ᵀs + ½|s|²) s.t. Au <= b + s, s >= 0``
    (``ρ = 1e6 (1 + |H|_F + |F|)``), both solved exactly by enumerating active sets (the
    second one over ``(u, s)``), so it traces into one graph for ``torch.export`` and ONNX.
    Its cost grows with the number of candidate sets: meant for the few rows of a CBF layer.
    Inputs are not checked (shapes are the caller's; ``H`` must be positive definite). It is
    for inference: gradients through it are not defined (the rejected candidates can carry
    infinities into the backward pass); train with :func:`abnet.qp.solve_qp`.

    Args:
        H: ``(N, q, q)`` or ``None`` (identity).
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.

    Returns:
        ``u (N, q)`` in the dtype of ``F`` (computed in float64) and ``feasible (N,)`` bool
        (False wherever ``u`` is not finite, e.g. inputs whose solution overflows).
    """
    f64 = torch.float64
    F64, A64, b64 = F.to(f64), A.to(f64), b.to(f64)
    n, m, q = A64.shape
    eye_q = torch.eye(q, dtype=f64, device=F.device).expand(n, q, q)
    if H is None:
        H_inv = None
        h_norm = torch.full_like(F64[:, 0], math.sqrt(q))
    else:
        H64 = H.to(f64)
        H_inv = _spd_solve(H64, eye_q)
        h_norm = H64.flatten(1).square().sum(-1).sqrt()
    if m == 1:  # one obstacle: the closed form (a graph ~1/4 the size)
        u, found = _one_row(H_inv, F64, A64[:, 0], b64[:, 0])
    else:
        u, found = _enumerate(H_inv, F64, A64, b64)
    if m <= 1:
        # one row is infeasible only when a = 0 and b < 0: the least violation then leaves u
        # free, and its optimum is u0, which _enumerate returns where nothing is found
        return _finite(u.to(F.dtype), found)
    # least violation over (u, s): Hessian blockdiag(H/ρ, I), linear (F/ρ, 1)
    rho = RELAX_WEIGHT * (1 + h_norm + F64.square().sum(-1).sqrt())
    eye_m = torch.eye(m, dtype=f64, device=F.device).expand(n, m, m)
    zeros_qm = F64.new_zeros(n, q, m)
    Hq_inv = eye_q if H_inv is None else H_inv
    Q_inv = torch.cat((torch.cat((Hq_inv * rho[:, None, None], zeros_qm), -1),
                       torch.cat((zeros_qm.mT, eye_m), -1)), -2)
    p = torch.cat((F64 / rho[:, None], F64.new_ones(n, m)), -1)
    G = torch.cat((torch.cat((A64, -eye_m), -1), torch.cat((zeros_qm.mT, -eye_m), -1)), -2)
    h = torch.cat((b64, b64.new_zeros(n, m)), -1)
    # (independence to the scale of its rows: see ``independent`` of _enumerate)
    y, _ = _enumerate(Q_inv, p, G, h, HADAMARD_TOL[f64] / rho.square())
    u = torch.where(found[:, None], u, y[:, :q])
    return _finite(u.to(F.dtype), found)


def _finite(u: Tensor, found: Tensor) -> tuple[Tensor, Tensor]:
    """``u`` and ``found``, where a control that is not finite (overflow) is not found."""
    return u, found & torch.isfinite(u).all(-1)
