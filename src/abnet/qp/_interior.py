"""Batched primal-dual interior point (Mehrotra predictor-corrector) with an implicit backward.

Solves ``min ½xᵀQx + pᵀx  s.t.  Gx <= h`` for a batch with slacks ``s = h - Gx >= 0`` and
multipliers ``λ >= 0``. Each Newton step eliminates ``s`` and ``λ`` and factors the ``n x n``
matrix ``Q + Gᵀ diag(λ/s) G`` (one batched Cholesky per iteration, reused by the corrector).
The final iterate is polished by solving the KKT system of its active set exactly. The backward
pass differentiates the KKT conditions at the solution (as in OptNet, Amos & Kolter 2017)
instead of the iterations; it supports first derivatives only (a second one raises, see
:func:`~abnet.qp._check.first_derivatives_only`). Iterates run in float64 whatever
the input dtype.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ._check import first_derivatives_only
from ._linalg import norm

# Relative tolerance on the KKT residuals at which a sample stops iterating (in practice the
# round-off floor below ends most solves).
IP_TOL = 1e-15
# A sample whose residuals are below this also stops once they no longer halve per iteration
# (round-off floor), and after the last iteration it counts as solved.
IP_ACCEPT_TOL = 1e-8
IP_MAX_ITER = 50
# Weight of the elastic slack in the least-violation problem, times the problem scale
# 1 + |H|_F + |F| (see ``solve_relaxed``).
RELAX_WEIGHT = 1e6
# Relative eigenvalue below which active rows count as linearly dependent in the backward pass.
DEPENDENT_TOL = 1e-12


def _spd_solver(K: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    """``r (N, n) -> K⁻¹ r`` for a batch of SPD matrices ``K (N, n, n)``.

    Newton matrices of late iterations are very ill-conditioned, so this uses a (backward
    stable) Cholesky factorisation rather than the closed-form inverse of ``_linalg``.
    """
    if torch.compiler.is_compiling():  # (no exception inside a graph: same factor)
        chol, _ = torch.linalg.cholesky_ex(K)
        return lambda r: torch.cholesky_solve(r[..., None], chol)[..., 0]
    try:
        chol = torch.linalg.cholesky(K)
    except torch.linalg.LinAlgError:  # lost definiteness to round-off: those samples stall
        chol, _ = torch.linalg.cholesky_ex(K)
    return lambda r: torch.cholesky_solve(r[..., None], chol)[..., 0]


def _normal_equations(Q, G, s, lam):
    """Newton solver eliminating ``ds`` and ``dλ``: factors ``Q + Gᵀ diag(λ/s) G`` (``n x n``).

    Fast (one Cholesky of the small ``n x n`` matrix), but forming ``GᵀWG`` loses precision when
    ``λ/s`` spans many orders of magnitude and ``Q`` is badly scaled (elastic problems).
    """
    w = lam / s
    solve = _spd_solver(Q + G.mT @ (w[..., None] * G))

    def direction(rd, rp, rc):
        dx = solve(-rd - (G.mT @ (w * rp - rc / s)[..., None])[..., 0])
        Gdx = (G @ dx[..., None])[..., 0]
        return dx, -rp - Gdx, w * (Gdx + rp) - rc / s

    return direction


def _augmented_system(Q, G, s, lam):
    """Newton solver on the ``(n + m)`` augmented system ``[[Q, Gᵀ], [G, -diag(s/λ)]]`` (LU).

    Slower than the normal equations but free of their cancellation; used for the elastic
    least-violation problem, whose Hessian mixes ``H`` and ``ρI`` with ``ρ ~ 1e6``.
    """
    n = Q.shape[-1]
    K = torch.cat((torch.cat((Q, G.mT), -1), torch.cat((G, torch.diag_embed(-s / lam)), -1)), -2)
    lu, pivots, _ = torch.linalg.lu_factor_ex(K)

    def direction(rd, rp, rc):
        rhs = torch.cat((-rd, rc / lam - rp), -1)
        sol = torch.linalg.lu_solve(lu, pivots, rhs[..., None])[..., 0]
        dx, dl = sol[:, :n], sol[:, n:]
        return dx, -rp - (G @ dx[..., None])[..., 0], dl

    return direction


def _max_step(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Largest ``α`` with ``v + α dv >= 0`` (``inf`` when ``dv >= 0``), per sample."""
    ratio = torch.where(dv < 0, -v / dv.clamp(max=-torch.finfo(v.dtype).tiny), torch.inf)
    return ratio.amin(-1)


def _residuals(Q, p, G, h, x, lam, s):
    """Scaled dual, primal and complementarity residuals, each ``(N,)``."""
    Qx = (Q @ x[..., None])[..., 0]
    Gtl = (G.mT @ lam[..., None])[..., 0]
    Gx = (G @ x[..., None])[..., 0]
    rd = Qx + p + Gtl
    rp = Gx + s - h
    inf_norm = lambda t: t.abs().amax(-1)  # noqa: E731
    obj = 0.5 * (x * Qx).sum(-1) + (p * x).sum(-1)
    err_d = inf_norm(rd) / (1 + inf_norm(p) + inf_norm(Qx) + inf_norm(Gtl))
    err_p = inf_norm(rp) / (1 + inf_norm(h) + inf_norm(Gx))
    err_c = (s * lam).sum(-1) / (1 + obj.abs())
    return rd, rp, torch.maximum(torch.maximum(err_d, err_p), err_c)


@torch.no_grad()
def interior_point(
    Q: torch.Tensor,
    p: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    augmented: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Solve a batch of convex QPs by Mehrotra's predictor-corrector method.

    Args:
        Q: ``(N, n, n)`` symmetric positive definite.
        p: ``(N, n)``.
        G: ``(N, m, n)``.
        h: ``(N, m)``.
        augmented: solve each Newton step on the augmented system (LU) instead of the normal
            equations (Cholesky); slower, robust to badly scaled problems.

    Returns:
        ``(x (N, n), λ (N, m), s (N, m), iterations (N,) long, solved (N,) bool)``; ``solved``
        is False where the residuals stayed above ``IP_ACCEPT_TOL`` (e.g. infeasible QPs).
    """
    n_batch, m, n = G.shape
    iters = torch.zeros(n_batch, dtype=torch.long, device=G.device)
    if m == 0:
        x = -_spd_solver(Q)(p)
        return x, h.clone(), h.clone(), iters, torch.ones_like(iters, dtype=torch.bool)
    Gt = G.mT
    step_solver = _augmented_system if augmented else _normal_equations
    # Start from the least-squares point of the KKT system with unit scaling, shifted into the
    # interior (the CVXOPT initialisation).
    x = _spd_solver(Q + Gt @ G)(-p + (Gt @ h[..., None])[..., 0])
    z = (G @ x[..., None])[..., 0] - h
    s, lam = -z, z.clone()
    s = s + (1 - s.amin(-1, keepdim=True)).clamp(min=0)
    lam = lam + (1 - lam.amin(-1, keepdim=True)).clamp(min=0)

    done = torch.zeros(n_batch, dtype=torch.bool, device=G.device)
    prev_err = torch.full((n_batch,), torch.inf, dtype=G.dtype, device=G.device)
    for it in range(IP_MAX_ITER + 1):
        rd, rp, err = _residuals(Q, p, G, h, x, lam, s)
        floor = (err <= IP_ACCEPT_TOL) & (err > 0.5 * prev_err)
        newly = ((err <= IP_TOL) | floor) & ~done
        prev_err = err
        iters = torch.where(newly, it, iters)
        done = done | newly
        # (under torch.compile every sample runs all iterations; done ones keep their iterate)
        if it == IP_MAX_ITER or (not torch.compiler.is_compiling() and bool(done.all())):
            break
        direction = step_solver(Q, G, s, lam)
        mu = (s * lam).sum(-1, keepdim=True) / m
        dx, ds, dl = direction(rd, rp, s * lam)  # affine (predictor) step
        alpha = torch.minimum(_max_step(s, ds), _max_step(lam, dl)).clamp(max=1)[:, None]
        mu_aff = ((s + alpha * ds) * (lam + alpha * dl)).sum(-1, keepdim=True) / m
        sigma = (mu_aff / mu).clamp(0, 1) ** 3
        rc = s * lam + ds * dl - sigma * mu
        dx, ds, dl = direction(rd, rp, rc)  # corrector
        alpha = (0.99 * torch.minimum(_max_step(s, ds), _max_step(lam, dl))).clamp(max=1)
        alpha = alpha[:, None]
        x_new, s_new, lam_new = x + alpha * dx, s + alpha * ds, lam + alpha * dl
        finite = (
            torch.isfinite(x_new).all(-1)
            & torch.isfinite(s_new).all(-1)
            & torch.isfinite(lam_new).all(-1)
            & (s_new > 0).all(-1)
            & (lam_new > 0).all(-1)
        )
        # Converged or numerically stalled samples keep their iterate.
        move = (~done & finite)[:, None]
        x = torch.where(move, x_new, x)
        s = torch.where(move, s_new, s)
        lam = torch.where(move, lam_new, lam)
        stalled = ~done & ~finite
        iters = torch.where(stalled, it + 1, iters)
        done = done | stalled
    iters = torch.where(done, iters, IP_MAX_ITER)
    x, lam, s, err = _polish(Q, p, G, h, x, lam, s)
    return x, lam, s, iters, err <= IP_ACCEPT_TOL


def _polish(Q, p, G, h, x, lam, s):
    """Refine an interior-point solution by solving the KKT system of its active set exactly.

    The first guess of the active set is the rows with ``λ_i > s_i``; where its KKT point is
    not exact (residual above ``EXACT_RESIDUAL``), also those with ``λ_i / max λ > s_i /
    max s`` (the same test free of the relative scale of multipliers and slacks: on a problem
    whose multipliers are small against its bounds, e.g. a cost nearly balanced by the
    constraints, the iterate stalls with ``λ_i < s_i`` on active rows; under
    ``torch.compile`` both are tried for every sample); where both fail, the ``k`` rows of
    largest ``(λ_i / max λ) / (s_i / max s)`` for ``k = 0 ... min(m, n)`` (an
    ill-conditioned ``Q`` also stalls with every ``λ_i`` of one size). For
    each guess the rows are taken as equalities and the others dropped, and the ``(n + m)``
    linear system is solved by LU; of the guesses tried, the one with the smallest KKT residual
    replaces the iterate where that residual is no worse or within ``10 * IP_TOL`` (a wrong
    guess leaves a dropped active row violated or a multiplier negative; dependent active rows
    fail). This brings non-degenerate solutions to round-off accuracy, which interior points
    alone reach slowly on badly scaled problems (the least-violation problem).

    Returns:
        ``(x, λ, s, err)`` with ``err`` the scaled KKT residual of the returned point.
    """
    n, m = Q.shape[-1], G.shape[-2]
    _, _, err = _residuals(Q, p, G, h, x, lam, s)
    # ``err`` is scaled by the largest terms, so it barely separates a near-solution from the
    # exact one; a polished point within the tolerance is preferred.
    limit = torch.clamp(err, min=10 * IP_TOL)
    tiny = torch.finfo(Q.dtype).tiny
    lam_n = lam / lam.amax(-1, keepdim=True).clamp(min=tiny)
    s_n = s / s.amax(-1, keepdim=True).clamp(min=tiny)
    compiling = torch.compiler.is_compiling()
    if compiling:  # (one graph: both first guesses for every sample)
        best = _solve_guesses(Q, p, G, h, torch.stack((lam > s, lam_n > s_n)))
    else:  # the second guess only where the first is not exact (usually no sample)
        best = _solve_guesses(Q, p, G, h, (lam > s)[None])
        missed = ~(best[3] <= EXACT_RESIDUAL)
        if m and bool(missed.any()):
            idx = torch.nonzero(missed)[:, 0]
            best = _keep_better(best, idx, _solve_guesses(
                Q[idx], p[idx], G[idx], h[idx], (lam_n[idx] > s_n[idx])[None]))
    missed = ~(best[3] <= limit)
    if m and (compiling or bool(missed.any())):
        # (eager: only the samples the first guesses missed, usually none)
        idx = torch.arange(len(x), device=x.device) if compiling else (
            torch.nonzero(missed)[:, 0])
        score = lam_n[idx] / s_n[idx].clamp(min=tiny)
        rank = torch.argsort(score, -1, descending=True).argsort(-1)  # 0: the largest score
        guesses = torch.stack([rank < k for k in range(min(m, n) + 1)])
        later = _solve_guesses(Q[idx], p[idx], G[idx], h[idx], guesses)
        best = _keep_better(best, idx, later, missed[idx])
    better = best[3] <= limit
    keep = better[:, None]
    return (
        torch.where(keep, best[0], x),
        torch.where(keep, best[1], lam),
        torch.where(keep, best[2], s),
        torch.where(better, best[3], err),
    )


# A polished point's scaled KKT residual at round-off (~1e-16 for the KKT points of the right
# active set): below it the first guess is taken without trying the second.
EXACT_RESIDUAL = 1e-13


def _keep_better(best, idx, later, where=None):
    """``best`` with its samples ``idx`` replaced by ``later``'s where that has less error."""
    take = later[3] < best[3][idx]
    if where is not None:
        take = take & where
    return tuple(t.index_copy(0, idx, torch.where(take.view(-1, *[1] * (t.dim() - 1)), new,
                                                  t[idx]))
                 for t, new in zip(best, later, strict=True))


def _solve_guesses(Q, p, G, h, active):
    """The KKT point of each guess ``active (k, N, m)`` of the active set, all in one solve.

    Returns:
        ``(x (N, n), λ (N, m), s (N, m), err (N,))`` of the guess with the smallest KKT
        residual per sample (``err`` infinite where every guess failed).
    """
    n, k = Q.shape[-1], len(active)
    on = active.to(Q.dtype)
    Qe, Ge = Q.expand(k, *Q.shape), G.expand(k, *G.shape)
    K = torch.cat(
        (
            torch.cat((Qe, Ge.mT * on[..., None, :]), -1),
            torch.cat((Ge * on[..., None], torch.diag_embed(1 - on)), -1),
        ),
        -2,
    )
    rhs = torch.cat((-p.expand(k, *p.shape), h * on), -1)
    sol, _ = torch.linalg.solve_ex(K, rhs[..., None])
    x, lam = sol[..., :n, 0], sol[..., n:, 0].clamp(min=0)
    s = (h - (G @ x[..., None])[..., 0]).clamp(min=0)
    _, _, err = _residuals(Q, p, G, h, x, lam, s)
    err, pick = torch.where(torch.isfinite(err), err, torch.inf).min(0)
    rows = torch.arange(Q.shape[0], device=Q.device)
    return x[pick, rows], lam[pick, rows], s[pick, rows], err


class _InteriorPointQP(torch.autograd.Function):
    """``x*(Q, p, G, h)`` with the backward pass of the differentiated KKT conditions."""

    @staticmethod
    def forward(ctx, Q, p, G, h, augmented=False):  # noqa: D102
        ctx.inputs = () if torch.compiler.is_compiling() else (Q, p, G, h)
        x, lam, s, iters, solved = interior_point(Q, p, G, h, augmented)
        ctx.save_for_backward(Q, G, x, lam, s)
        ctx.mark_non_differentiable(lam, s, iters, solved)
        return x, lam, s, iters, solved

    @staticmethod
    @first_derivatives_only
    def backward(ctx, grad_x, *_):  # noqa: D102
        Q, G, x, lam, s = ctx.saved_tensors
        # Differentiate the KKT system of the active rows S (λ > s) as the explicit method
        # does: Q a + G_Sᵀ w = -grad_x, G_S a = 0, i.e. a = -Q⁻¹(grad_x + G_Sᵀ w) with
        # (G_S Q⁻¹ G_Sᵀ) w = -G_S Q⁻¹ grad_x. Dependent active rows (duplicates, a row and its
        # negation) make that matrix singular; the system is consistent, and its minimum-norm
        # solution gives the unique a. Zero rows never bind.
        chol, _ = torch.linalg.cholesky_ex(Q)
        QG = torch.cholesky_solve(G.mT, chol)  # Q⁻¹ Gᵀ, (N, n, m)
        Qg = torch.cholesky_solve(grad_x[..., None], chol)[..., 0]
        M = G @ QG
        d = M.diagonal(dim1=-2, dim2=-1)
        nonzero = d > torch.finfo(d.dtype).tiny
        active = (lam > s) & nonzero
        w = _consistent_solve(M, -(G @ Qg[..., None])[..., 0], active)
        a = -Qg - (QG @ w[..., None])[..., 0]
        # Rows off S are absent from that system: their multipliers are zero in it. (The
        # iterate's λ_i on such rows is small but not zero, and times ``a``, of size
        # |Q⁻¹| |grad_x|, it gave A's gradient O(1) errors at cond(Q) 1e10.)
        lam = torch.where(active, lam, 0)
        grad_Q = 0.5 * (a[:, :, None] * x[:, None, :] + x[:, :, None] * a[:, None, :])
        grad_G = lam[:, :, None] * a[:, None, :] + w[:, :, None] * x[:, None, :]
        return grad_Q, a, grad_G, -w, None


def _consistent_solve(M: torch.Tensor, r: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Minimum-norm solution of ``M_SS w_S = r_S`` (``w = 0`` off ``S``) for PSD ``M``.

    Args:
        M: ``(N, m, m)`` positive semidefinite with positive diagonal on ``S``.
        r: ``(N, m)`` in the range of ``M_SS`` on ``S``.
        rows: ``(N, m)`` bool, the set ``S``.

    Returns:
        ``w (N, m)``. Eigenvalues of the unit-diagonal ``D M_SS D`` below ``DEPENDENT_TOL``
        times the largest are treated as zero (dependent rows).
    """
    on = rows.to(M.dtype)
    scale = torch.where(rows, M.diagonal(dim1=-2, dim2=-1), 1).rsqrt() * on
    Mn = M * (scale[:, :, None] * scale[:, None, :]) + torch.diag_embed(1 - on)
    e, V = torch.linalg.eigh(Mn)
    keep = e > DEPENDENT_TOL * e.amax(-1, keepdim=True)
    inv = torch.where(keep, 1 / torch.where(keep, e, 1), 0)
    wn = (V @ (inv * (V.mT @ (r * scale)[..., None])[..., 0])[..., None])[..., 0]
    return wn * scale


def solve_interior(
    Q: torch.Tensor, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable interior-point solution, computed in float64 and cast back.

    Args:
        Q: ``(N, n, n)``.
        p: ``(N, n)``.
        G: ``(N, m, n)``.
        h: ``(N, m)``.

    The residuals and the round-off floor of :func:`interior_point` have absolute terms (the
    ``1 +`` of their scales), so each problem is first normalised exactly by powers of two:
    the objective by ``c ~ max|Q|`` and the variables by ``σ ~ max(|p| / c, |h|)``, i.e. the
    QP ``(Q / c, p / (cσ), G, h / σ)`` with ``x = σ y`` (same minimiser; the factors are
    constants for autograd). Measured before: objectives times 2^-50 at condition 1e6 were off
    by 9e-3 relatively while reported solved.

    Returns:
        ``(x (N, n), iterations (N,), solved (N,))``.
    """
    f64 = torch.float64
    Q, p, G, h = Q.to(f64), p.to(f64), G.to(f64), h.to(f64)
    with torch.no_grad():
        c = _pow2(Q.abs().flatten(1).amax(1))
        size = p.abs().amax(1) / c
        if h.shape[1]:
            size = torch.maximum(size, h.abs().amax(1))
        sigma = _pow2(size)
    x, _, _, iters, solved = _InteriorPointQP.apply(
        Q / c[:, None, None], p / (c * sigma)[:, None], G, h / sigma[:, None]
    )
    return (x * sigma[:, None]).to(p.dtype), iters, solved


def _pow2(x: torch.Tensor) -> torch.Tensor:
    """A power of two ``t`` with ``t <= x < 2t`` (1 where ``x = 0``): scaling by it is exact."""
    e = torch.frexp(x).exponent
    return torch.ldexp(torch.ones_like(x), torch.where(x > 0, e - 1, 0))


def solve_relaxed(
    H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-violation control of a batch of (possibly infeasible) QPs.

    Solves, over ``(u, s)``,
    ``min ½uᵀHu + Fᵀu + ρ(1ᵀs + ½|s|²)  s.t.  Au <= b + s,  s >= 0``
    with ``ρ = RELAX_WEIGHT * (1 + |H|_F + |F|)`` per sample (treated as a constant by autograd).
    The penalty is exact (``s = 0``) for feasible QPs whose multipliers are below ``ρ``.

    Args:
        H: ``(N, q, q)`` or ``None`` (identity).
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.

    Returns:
        ``(u (N, q), iterations (N,))``.
    """
    n_batch, m, q = A.shape
    f64 = torch.float64
    F64, A64, b64 = F.to(f64), A.to(f64), b.to(f64)
    eye_q = torch.eye(q, dtype=f64, device=A.device).expand(n_batch, q, q)
    H64 = eye_q if H is None else H.to(f64)
    rho = RELAX_WEIGHT * (1 + norm(H64.detach().flatten(-2)) + norm(F64.detach()))
    # The objective is divided by ρ so that the elastic part is O(1) (same minimiser).
    eye_m = torch.eye(m, dtype=f64, device=A.device).expand(n_batch, m, m)
    zeros_qm = A64.new_zeros(n_batch, q, m)
    Q = torch.cat(
        (torch.cat((H64 / rho[:, None, None], zeros_qm), -1), torch.cat((zeros_qm.mT, eye_m), -1)),
        -2,
    )
    p = torch.cat((F64 / rho[:, None], F64.new_ones(n_batch, m)), -1)
    G = torch.cat(
        (torch.cat((A64, -eye_m), -1), torch.cat((zeros_qm.mT, -eye_m), -1)),
        -2,
    )
    h = torch.cat((b64, b64.new_zeros(n_batch, m)), -1)
    x, _, _, iters, _ = _InteriorPointQP.apply(Q, p, G, h, True)
    return x[:, :q].to(F.dtype), iters
