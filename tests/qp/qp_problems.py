"""QP instances and an independent reference solver (quadprog) for the abnet.qp tests.

Every generator returns float64 tensors ``H (N, q, q), F (N, q), A (N, m, q), b (N, m)`` of
feasible problems unless its name says otherwise.
"""

from __future__ import annotations

import numpy as np
import torch

f64 = torch.float64


def random_spd(n: int, q: int, gen: torch.Generator, cond: float = 10.0) -> torch.Tensor:
    """SPD matrices with eigenvalues in ``[1, cond]`` and random orientation."""
    Q, _ = torch.linalg.qr(torch.randn(n, q, q, generator=gen, dtype=f64))
    eig = torch.exp(torch.rand(n, q, generator=gen, dtype=f64) * np.log(cond))
    return Q @ torch.diag_embed(eig) @ Q.mT


def cbf_instances(n: int, m: int, q: int, gen: torch.Generator, return_point: bool = False):
    """CBF-shaped QPs: nonempty feasible set, reference control often outside it.

    A feasible point ``u_f`` is drawn, rows ``b = A u_f + margin`` (margins ~ U(0, 1)), and the
    unconstrained optimum ``u_ref = -H⁻¹F`` is drawn wider so that constraints are often active.
    """
    H = random_spd(n, q, gen)
    A = torch.randn(n, m, q, generator=gen, dtype=f64)
    u_f = torch.randn(n, q, generator=gen, dtype=f64)
    b = (A @ u_f[..., None])[..., 0] + torch.rand(n, m, generator=gen, dtype=f64)
    u_ref = 3 * torch.randn(n, q, generator=gen, dtype=f64)
    F = -(H @ u_ref[..., None])[..., 0]
    return (H, F, A, b, u_f) if return_point else (H, F, A, b)


def degenerate_instances(kind: str, n: int, gen: torch.Generator, q: int = 2, m: int = 4):
    """Feasible CBF-shaped QPs with a degenerate pair of rows 0 and 1.

    Kinds: ``"duplicate"`` (row 1 = row 0), ``"parallel"`` (row 1 = c * row 0, c > 0, other
    bound), ``"band"`` (row 1 = -c * row 0, nonempty band), ``"equality"`` (row 1 = -row 0 with
    b_1 = -b_0), ``"zero"`` (row 1 = 0, b_1 >= 0), ``"at_optimum"`` (row 1 passes through the
    unconstrained optimum, sometimes with row 0), ``"scaled"`` (rows scaled by 1e-3 ... 1e3).
    """
    H, F, A, b, u_f = cbf_instances(n, m, q, gen, return_point=True)
    c = 0.5 + torch.rand(n, 1, generator=gen, dtype=f64)
    if kind == "duplicate":
        A[:, 1], b[:, 1] = A[:, 0], b[:, 0]
    elif kind == "parallel":
        margin = b[:, 0] - (A[:, 0] * u_f).sum(-1)
        # sometimes the tighter one, always satisfied by u_f
        extra = (torch.rand(n, generator=gen, dtype=f64) - 0.3) * margin
        A[:, 1] = c * A[:, 0]
        b[:, 1] = c[:, 0] * (b[:, 0] + extra)
    elif kind == "band":
        # a·u <= b0 and a·u >= b0 - width, both satisfiable at the feasible point
        width = 0.2 + torch.rand(n, generator=gen, dtype=f64)
        s = (A[:, 0] * u_f).sum(-1)
        b[:, 0] = s + width * torch.rand(n, generator=gen, dtype=f64)
        A[:, 1] = -c * A[:, 0]
        b[:, 1] = -c[:, 0] * (b[:, 0] - width)
    elif kind == "equality":
        b[:, 0] = (A[:, 0] * u_f).sum(-1)  # the line a·u = b0 passes through u_f
        A[:, 1] = -A[:, 0]
        b[:, 1] = -b[:, 0]
    elif kind == "zero":
        A[:, 1] = 0.0
        b[:, 1] = torch.rand(n, generator=gen, dtype=f64) * (torch.rand(n, generator=gen) > 0.5)
    elif kind == "at_optimum":
        # u0 = -H⁻¹F is feasible; row 1 (half of the time also row 0) passes through it
        u0 = -torch.linalg.solve(H, F)
        b = (A @ u0[..., None])[..., 0] + torch.rand(n, m, generator=gen, dtype=f64)
        b[:, 1] = (A[:, 1] * u0).sum(-1)
        both = torch.rand(n, generator=gen) > 0.5
        b[both, 0] = (A[both, 0] * u0[both]).sum(-1)
    elif kind == "scaled":
        scale = 10.0 ** (6 * torch.rand(n, m, generator=gen, dtype=f64) - 3)
        A, b = A * scale[..., None], b * scale
    else:
        raise ValueError(kind)
    return H, F, A, b


def infeasible_instances(n: int, gen: torch.Generator, q: int = 2, m: int = 4):
    """QPs with an empty feasible set: rows 0 and 1 form an empty band."""
    H, F, A, b = cbf_instances(n, m, q, gen)
    A[:, 1] = -A[:, 0]
    b[:, 1] = -b[:, 0] - 0.1 - torch.rand(n, generator=gen, dtype=f64)
    return H, F, A, b


def strict_instances(n: int, q: int, m: int, k: int, gen: torch.Generator, cond: float = 10.0):
    """Known-answer QPs with strict complementarity: rows ``< k`` active with λ in [0.5, 1.5],
    the others inactive with slack in [0.5, 1.5]; eigenvalues of H in ``[1, cond]``. Returns
    ``(H, F, A, b, u_star, lam_star)``.
    """
    H = random_spd(n, q, gen, cond=cond)
    A = torch.randn(n, m, q, generator=gen, dtype=f64)
    u = torch.randn(n, q, generator=gen, dtype=f64)
    slack = torch.zeros(n, m, dtype=f64)
    slack[:, k:] = 0.5 + torch.rand(n, m - k, generator=gen, dtype=f64)
    b = (A @ u[..., None])[..., 0] + slack
    lam = torch.zeros(n, m, dtype=f64)
    lam[:, :k] = 0.5 + torch.rand(n, k, generator=gen, dtype=f64)
    F = -(H @ u[..., None])[..., 0] - (A.mT @ lam[..., None])[..., 0]
    return H, F, A, b, u, lam


def reference_solve(H, F, A, b, simplify: bool = True) -> np.ndarray:
    """Solve each QP with quadprog after removing the degeneracies it cannot handle.

    With ``simplify`` rows are normalised; zero rows are dropped (they must read 0 <= b); of
    parallel rows with the same direction the tightest is kept; opposite rows with
    ``b_0 + b_1 = 0`` become one equality.
    quadprog solves ``min ½xᵀGx - aᵀx  s.t.  Cᵀx >= b`` (first ``meq`` rows equalities).
    """
    import quadprog

    out = []
    for Hi, Fi, Ai, bi in zip(H.numpy(), F.numpy(), A.numpy(), b.numpy(), strict=True):
        if not simplify:
            out.append(quadprog.solve_qp(Hi, -Fi, -Ai.T, -bi)[0])
            continue
        norms = np.linalg.norm(Ai, axis=1)
        keep = norms > 0
        assert np.all(bi[~keep] >= 0), "zero row with b < 0: infeasible"
        rows, rhs = Ai[keep] / norms[keep, None], bi[keep] / norms[keep]
        eq, ineq = [], []
        used = np.zeros(len(rows), bool)
        for i in range(len(rows)):
            if used[i]:
                continue
            same = [j for j in range(i, len(rows)) if np.allclose(rows[j], rows[i], atol=1e-12)]
            used[same] = True
            ineq.append((rows[i], min(rhs[j] for j in same)))
        merged = []
        for a, r in ineq:
            twin = [k for k, (a2, r2) in enumerate(merged) if np.allclose(a2, -a, atol=1e-12)]
            if twin and abs(merged[twin[0]][1] + r) < 1e-12:
                eq.append((a, r))
                merged.pop(twin[0])
            else:
                merged.append((a, r))
        cons = eq + merged
        if cons:
            C = -np.stack([a for a, _ in cons], 1)
            bb = -np.array([r for _, r in cons])
            x = quadprog.solve_qp(Hi, -Fi, C, bb, len(eq))[0]
        else:
            x = np.linalg.solve(Hi, -Fi)
        out.append(x)
    return np.stack(out)


def relax_weight(H, F) -> torch.Tensor:
    """The documented weight ρ = 1e6 (1 + |H|_F + |F|) of the least-violation problem."""
    return 1e6 * (1 + torch.linalg.matrix_norm(H) + torch.linalg.vector_norm(F, dim=-1))


def reference_relaxed(H, F, A, b) -> np.ndarray:
    """Least-violation control via quadprog on the elastic problem over ``(u, s)``."""
    import quadprog

    rho = relax_weight(H, F).numpy()
    out = []
    for Hi, Fi, Ai, bi, r in zip(H.numpy(), F.numpy(), A.numpy(), b.numpy(), rho, strict=True):
        m, q = Ai.shape
        G = np.zeros((q + m, q + m))
        G[:q, :q], G[q:, q:] = Hi, r * np.eye(m)
        a = -np.concatenate([Fi, r * np.ones(m)])
        # Au - s <= b  ->  -Au + s >= -b ;  s >= 0
        C = np.zeros((q + m, 2 * m))
        C[:q, :m], C[q:, :m], C[q:, m:] = -Ai.T, np.eye(m), np.eye(m)
        bb = np.concatenate([-bi, np.zeros(m)])
        # scaled by 1/ρ: quadprog's dual method fails on the unscaled problem
        out.append(quadprog.solve_qp(G / r, a / r, C, bb)[0][:q])
    return np.stack(out)


def exact_solve(H, F, A, b, digits: int = 80) -> dict:
    """The exact answer of one QP whose data are the given float64 numbers, by mpmath.

    Independent of ``abnet.qp``: with ``u0 = -H⁻¹F`` and ``g_j = H⁻¹a_j`` solved to ``digits``
    significant digits (any exponent, so magnitudes from 1e-300 to 1e308 need no scaling),
    every candidate active set ``S`` (``|S| <= q``) of linearly independent rows gives
    ``λ_S = (A_S H⁻¹ A_Sᵀ)⁻¹ (A_S u0 - b_S)`` and ``u = u0 - Σ λ_j g_j``; the KKT point
    (``λ_S >= 0``, ``A u <= b``) is the minimiser, and none means the QP is infeasible. Rows
    count as dependent where ``det`` of the unit-diagonal ``A_S H⁻¹ A_Sᵀ`` is below
    ``1e-50`` (exactly parallel rows give ~1e-80; float64 rows at an angle of 1e-16, 1e-32).

    Args:
        H: ``(q, q)`` symmetric, F: ``(q,)``, A: ``(m, q)``, b: ``(m,)`` (float64 arrays, no
            zero row).
        digits: working precision.

    Returns:
        ``{"spd", "cond", "feasible", "u", "obj", "lam", "u0"}``: whether ``H`` is positive
        definite (exactly, to ``digits``), the condition number of ``D H D`` with
        ``D = diag(H)^-1/2`` (inf when not positive definite), and where ``H`` is positive
        definite whether the QP is feasible, its minimiser, optimal objective, multipliers
        ``(m,)`` and unconstrained minimiser ``-H⁻¹F`` (``mpf`` lists / values).
    """
    import itertools

    import mpmath

    with mpmath.workdps(digits):
        mpf = mpmath.mpf
        q, m = len(F), len(b)
        Hm = mpmath.matrix([[mpf(float(x)) for x in row] for row in np.asarray(H)])
        Fm = [mpf(float(x)) for x in np.asarray(F)]
        Am = [[mpf(float(x)) for x in row] for row in np.asarray(A).reshape(m, q)]
        bm = [mpf(float(x)) for x in np.asarray(b)]
        out = {"spd": False, "cond": mpmath.inf}
        if any(Hm[i, i] <= 0 for i in range(q)):
            return out
        d = [1 / mpmath.sqrt(Hm[i, i]) for i in range(q)]
        eig = mpmath.eigsy(mpmath.matrix([[Hm[i, j] * d[i] * d[j] for j in range(q)]
                                          for i in range(q)]), eigvals_only=True)
        low, high = min(eig), max(eig)
        if low <= 0:
            return out
        out.update(spd=True, cond=high / low)
        dot = lambda x, y: mpmath.fsum(s * t for s, t in zip(x, y, strict=True))  # noqa: E731
        solve = lambda rhs: list(mpmath.lu_solve(Hm, mpmath.matrix(rhs)))  # noqa: E731
        u0 = solve([-x for x in Fm])
        g = [solve(a) for a in Am]  # H⁻¹a_j
        gram = [[dot(a, gj) for gj in g] for a in Am]
        r = [dot(a, u0) - bj for a, bj in zip(Am, bm, strict=True)]
        tol = mpf(10) ** (35 - digits)  # round-off, times a KKT condition number up to 1e35
        best = None
        for k in range(min(q, m) + 1):
            for S in itertools.combinations(range(m), k):
                lam_s = []
                if k:
                    scale = [1 / mpmath.sqrt(gram[i][i]) for i in S]
                    M = mpmath.matrix([[gram[i][j] * scale[x] * scale[y]
                                        for y, j in enumerate(S)] for x, i in enumerate(S)])
                    if mpmath.det(M) < mpf(10) ** -50:  # dependent rows: not a candidate
                        continue
                    rhs = mpmath.matrix([r[i] * scale[x] for x, i in enumerate(S)])
                    lam_s = [v * c for v, c in zip(mpmath.lu_solve(M, rhs), scale, strict=True)]
                u = list(u0)
                for lam_j, j in zip(lam_s, S, strict=True):
                    u = [x - lam_j * y for x, y in zip(u, g[j], strict=True)]
                size = sum(abs(x) for x in u)
                lam_size = max((abs(x) for x in lam_s), default=0)
                ok = all(x >= -tol * lam_size for x in lam_s) and all(
                    dot(a, u) - bj <= tol * (abs(bj) + sum(abs(x) for x in a) * size)
                    for a, bj in zip(Am, bm, strict=True)
                )
                if ok:
                    lam = [mpf(0)] * m
                    for t, row in enumerate(S):
                        lam[row] = lam_s[t]
                    best = (u, lam)
                    break  # the minimiser of a strictly convex QP is unique
            if best is not None:
                break
        out["u0"] = u0
        out["feasible"] = best is not None
        if best is not None:
            u, lam = best
            out.update(u=u, lam=lam, obj=exact_objective(Hm, Fm, u))
        return out


def exact_objective(H, F, u):
    """``½uᵀHu + Fᵀu`` in mpmath (``H`` an ``mpmath.matrix`` or array, ``u`` any numbers)."""
    import mpmath

    q = len(F)
    mpf = mpmath.mpf
    h = (lambda i, j: H[i, j]) if isinstance(H, mpmath.matrix) else (
        lambda i, j: mpf(float(H[i][j])))
    u = [mpf(float(x)) if not isinstance(x, mpmath.mpf) else x for x in u]
    F = [mpf(float(x)) if not isinstance(x, mpmath.mpf) else x for x in F]
    quad = mpmath.fsum(u[i] * h(i, j) * u[j] for i in range(q) for j in range(q))
    return quad / 2 + mpmath.fsum(f * x for f, x in zip(F, u, strict=True))
