"""``solve_qp``: the one entry point of :mod:`abnet.qp`."""

from __future__ import annotations

from dataclasses import replace
from typing import Literal, overload

import torch

from .._errors import InfeasibleQPError
from . import _fast, _native
from ._check import (
    EXPLICIT_MAX_COND,
    EmptyProblem,
    Problem,
    _unravel,
    check_inputs,
    num_candidates,
)
from ._explicit import ExplicitQP
from ._info import QPInfo
from ._interior import solve_interior, solve_relaxed
from ._linalg import norm

# Tolerance of A u <= b, relative to the per-row scale of ``_row_scale``, for reporting a QP
# feasible. Problems are solved in float64 whatever the input dtype, so it does not depend on it.
FEASIBLE_TOL = 1e-7
# The explicit method re-solves samples the interior point misses while C(m, <=q) * m is at
# most this (memory of its KKT fallback per sample, in floats).
SECOND_OPINION_MAX = 20_000
# Beyond this estimate of cond(D H D), D = diag(H)^-1/2 (the conditioning that no rescaling of
# the variables removes), H is numerically singular in float64: its rounding errors alone move
# the minimiser by O(1), and ``solve_qp`` refuses it.
SINGULAR_COND = 1e14
# Relative tolerance for reporting a constraint as active (binding) in ``QPInfo.active``.
ACTIVE_TOL = {torch.float32: 1e-4, torch.float64: 1e-7}


@overload
def solve_qp(
    H: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    *,
    method: str = ...,
    on_infeasible: str = ...,
    return_info: Literal[False] = ...,
) -> torch.Tensor: ...


@overload
def solve_qp(
    H: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    *,
    method: str = ...,
    on_infeasible: str = ...,
    return_info: Literal[True],
) -> tuple[torch.Tensor, QPInfo]: ...


def solve_qp(
    H: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    *,
    method: str = "auto",
    on_infeasible: str = "relax",
    return_info: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, QPInfo]:
    """Solve a batch of QPs ``argmin_u ½uᵀHu + Fᵀu  s.t.  A u <= b``, differentiably.

    This is the QP of each BarrierNet head, eq. (6)-(7) of the ABNet paper (``eqn:bnet``,
    ``eqn:bnet_c``), with the HOCBF constraints written as rows of ``A u <= b``.

    Leading dimensions of all inputs broadcast. Output dtype and device follow the inputs
    (float32 or float64, CPU or CUDA). Gradients flow to ``H``, ``F``, ``A`` and ``b``: first
    derivatives, in reverse mode (``backward``, ``torch.autograd.grad``, also with
    ``create_graph=True``). Every other kind raises one ``RuntimeError`` on every path: a
    second derivative (differentiating such a gradient, ``hessian``, ``gradgradcheck``),
    forward-mode AD (``forward_ad.make_dual``), ``torch.func`` transforms (``vmap``, ``grad``,
    ``jacrev``, ``jacfwd``, ``jvp``) and batched gradients (``is_grads_batched``,
    ``jacobian(vectorize=True)``); a batch of problems is one call along the leading
    dimensions.

    Every method computes in float64, whatever the input dtype (the systems are at most
    ``q x q``), and rounds ``u`` to the input dtype at the end, so float32 results are the
    float64 solution of the float32 data to within float32 rounding. Float64 problems with
    entries beyond ``1e60``, or with a nonzero row of ``A``, ``H`` or all of ``F`` and ``b``
    below ``1e-60``, are first rescaled exactly by powers of two (objective, each row, the
    variables); the answer is that of the unscaled problem. A bound ``|b_j| / max|a_j|`` beyond
    the float64 range is refused (``ValueError``).

    Samples whose ``H`` has a condition number estimate ``max|H| max|H⁻¹|`` above ``1e10``
    are solved by ``"general"`` whatever the method (the explicit closed forms lose their
    digits there); an ``H`` whose estimate stays above ``1e14`` after scaling its diagonal to
    one is numerically singular and refused (``ValueError``).

    Solver methods:
        ``"explicit"``: exact solution by enumerating every active set of at most ``q`` rows and
        solving its KKT system in closed form for the whole batch; the backward pass is one
        small batched solve on the selected active set. Exact for
        any ``m`` (cost grows with ``sum_{k<=q} C(m, k)``). Samples whose selection is not
        verified (no KKT point, or a binding row outside a set chosen among near-ties) are
        selected again among the verified KKT points.
        ``"general"``: batched primal-dual interior point (Mehrotra predictor-corrector,
        finished by an exact solve on the identified active set); the backward pass
        differentiates the KKT system of the active rows, reducing linearly dependent ones
        (duplicates, a row with its negation, zero rows), so it is finite for every sample.
        Tested to 1e-6 against quadprog (typically ~1e-12; degenerate problems with weakly
        active constraints are the least accurate).
        ``"auto"``: ``"explicit"`` for ``m <= 64, 32, 12, 7, 7`` at ``q = 1 ... 5`` (the
        measured switch points, ``benchmarks/qp_switch.py``), for larger ``q`` while there are
        at most 64 candidate sets; else ``"general"``. The choice never depends on grad mode.

    Infeasible QPs are never silent. With ``on_infeasible="relax"`` their solution is the
    least-violation control ``min ½uᵀHu + Fᵀu + ρ(1ᵀs + ½|s|²) s.t. Au <= b + s, s >= 0`` with
    ``ρ = 1e6 (1 + |H|_F + |F|)`` per sample, computed for the infeasible samples only, and
    ``info.feasible`` is False there; ``on_infeasible="raise"`` raises
    :class:`abnet.InfeasibleQPError` listing their leading indices and least violations.
    ``info.feasible`` is True only for a ``u`` verified by its method whose rows satisfy
    ``(A u - b)_j <= 1e-7 (|b_j| + |a_j| (|u| + |u_0|))``, ``u_0 = -H⁻¹F`` (each row against its
    own scale; ``|u_0|`` is an absolute floor when ``b ≈ 0`` and ``u ≈ 0``). A sample the
    chosen method misses is solved again by the other method (``explicit`` after ``general``
    where the enumeration is small; ``general`` after ``explicit`` where the least-violation
    control violates nothing) and stays flagged infeasible unless that solve is verified.

    Args:
        H: ``(..., q, q)`` symmetric positive definite, or ``None`` for the identity.
        F: ``(..., q)`` linear cost.
        A: ``(..., m, q)`` constraint matrix; ``m = 0`` is allowed (``u = -H⁻¹F``).
        b: ``(..., m)`` constraint bounds.
        method: ``"auto"``, ``"explicit"`` or ``"general"``.
        on_infeasible: ``"relax"`` or ``"raise"``.
        return_info: also return a :class:`QPInfo`.

    Returns:
        ``u`` ``(..., q)``, or ``(u, info)`` when ``return_info`` is True.

    Raises:
        TypeError: non-tensor inputs, non-floating or mixed dtypes.
        ValueError: inconsistent shapes, mixed devices or the meta device, sparse layouts,
            NaN/Inf, ``H`` not symmetric positive definite, unknown ``method``/``on_infeasible``.
        RuntimeError: inputs of a ``torch.func`` transform or with a forward-mode tangent (and,
            when one is taken, a second derivative; see above).
        InfeasibleQPError: some QP is infeasible and ``on_infeasible="raise"``.

    Example:
        >>> import torch
        >>> A = torch.tensor([[1.0, 1.0]]); b = torch.tensor([1.0])
        >>> solve_qp(None, torch.tensor([-2.0, -2.0]), A, b)
        tensor([0.5000, 0.5000])
    """
    if not return_info:  # small CPU problems: one C call each way, else None (see _fast.py)
        u_fast = _fast.solve(H, F, A, b, method, on_infeasible)
        if u_fast is not None:
            return u_fast
    return _solve_qp(H, F, A, b, method, on_infeasible, return_info)


def _solve_qp(
    H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor, method: str,
    on_infeasible: str, return_info: bool,
) -> torch.Tensor | tuple[torch.Tensor, QPInfo]:
    """:func:`solve_qp` without its small-problem path (the general one, for every input)."""
    prob = check_inputs(H, F, A, b, method, on_infeasible)
    if isinstance(prob, EmptyProblem):
        return _empty(prob, return_info)
    v, iterations, feasible = _solve(prob)  # v: solution of the stored (scaled) problem
    u = v if prob.u_scale is None else v * prob.u_scale[:, None]

    shape = prob.batch_shape
    if torch.compiler.is_compiling() and prob.on_infeasible == "raise":
        torch._assert_async(feasible.all(), "some QPs are infeasible (on_infeasible='raise')")
    elif prob.on_infeasible == "raise" and not bool(feasible.all()):
        bad = torch.nonzero(~feasible)[:, 0]
        raise InfeasibleQPError(
            tuple(_unravel(i, tuple(shape)) for i in bad.tolist()),
            tuple(_violation(prob, v.detach(), bad).amax(-1).tolist()),
        )
    out = u if u.dtype == prob.dtype else u.to(prob.dtype)
    out = out.reshape(*shape, prob.q)
    if not return_info:
        return out
    with torch.no_grad():
        # at the returned u: after rescaling and rounding to the output dtype
        flat_u = out.detach().reshape(-1, prob.q).to(torch.float64)
        if prob.u_scale is not None:
            flat_u = flat_u / prob.u_scale[:, None]
        if prob.native:  # the same two quantities in one compiled pass
            max_violation, active = _native.info(prob.H_inv, prob.F, prob.A, prob.b,
                                                 prob.b_scale, flat_u, ACTIVE_TOL[prob.dtype])
        else:
            violation = _violation(prob, flat_u)
            max_violation = violation.amax(-1) if prob.m else violation.new_zeros(len(flat_u))
            active = _scaled_slack(prob, flat_u) >= -ACTIVE_TOL[prob.dtype]
    info = QPInfo(
        feasible=feasible.reshape(shape),
        max_violation=max_violation.to(prob.dtype).reshape(shape),
        active=active.reshape(*shape, prob.m),
        iterations=None if iterations is None else iterations.reshape(shape),
        method=prob.method,
    )
    return out, info


def _empty(prob: EmptyProblem, return_info: bool) -> torch.Tensor | tuple[torch.Tensor, QPInfo]:
    """:func:`solve_qp` of a batch of no problems: ``u (*batch, q)`` and its empty info."""
    out = prob.solution()
    if not return_info:
        return out
    shape, device = prob.batch_shape, out.device
    info = QPInfo(
        feasible=torch.ones(shape, dtype=torch.bool, device=device),
        max_violation=torch.zeros(shape, dtype=prob.dtype, device=device),
        active=torch.zeros(*shape, prob.m, dtype=torch.bool, device=device),
        iterations=None if prob.method == "explicit" else torch.zeros(
            shape, dtype=torch.long, device=device),
        method=prob.method,
    )
    return out, info


def _solve(prob: Problem) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Solve the standard-form problem: ``u (N, q)``, ``iterations (N,)`` or None, ``feasible``.

    Samples the interior point does not solve are tried by the enumeration where it is small
    (it does not stall on badly scaled feasible problems). Samples still unsolved get the
    least-violation control. After the explicit method, a relaxed control that violates
    nothing means the QP is feasible but was missed (e.g. its optimal active set is nearly
    dependent): it is solved again by the interior point, and stays flagged infeasible unless
    that solve is verified (the relaxed control is not accurate enough to call it solved).
    """
    if torch.compiler.is_compiling():
        return _solve_traced(prob)
    if prob.method == "explicit":
        u, found = _solve_explicit(prob)
        iterations = None
        ill = _ill_conditioned(prob)
        if ill is not None and bool(ill.any()):
            idx = torch.nonzero(ill)[:, 0]
            _refuse_singular(prob, idx)
            u_2, _, ok_2 = _solve_general(_subset(prob, idx))
            u, found = u.index_copy(0, idx, u_2), found.index_copy(0, idx, ok_2)
    else:
        ill = _ill_conditioned(prob)
        if ill is not None and bool(ill.any()):
            _refuse_singular(prob, torch.nonzero(ill)[:, 0])
        u, iterations, found = _solve_general(prob)
        if not bool(found.all()) and _second_opinion_allowed(prob):
            idx = torch.nonzero(~found)[:, 0]
            u_2, ok_2 = _solve_explicit(_subset(prob, idx))
            u = u.index_copy(0, idx, torch.where(ok_2[:, None], u_2, u[idx]))
            found = found.index_copy(0, idx, ok_2)
    if bool(found.all()):
        return u, iterations, found

    idx = torch.nonzero(~found)[:, 0]
    sub = _subset(prob, idx)
    u_r, iters_r = solve_relaxed(sub.H, sub.F, sub.A, sub.b)
    ok_r = torch.zeros_like(found[idx])
    if prob.method == "explicit":
        near = _primal_ok(sub, u_r.detach())
        if bool(near.any()):
            j = torch.nonzero(near)[:, 0]
            u_2, _, ok_2 = _solve_general(_subset(sub, j))
            u_r = u_r.index_copy(0, j, torch.where(ok_2[:, None], u_2, u_r[j]))
            ok_r = ok_r.index_copy(0, j, ok_2)
    u = u.index_copy(0, idx, u_r)
    if iterations is not None:
        iterations = iterations.index_copy(0, idx, iters_r)
    return u, iterations, found.index_copy(0, idx, ok_r)


def _solve_traced(prob: Problem) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """:func:`_solve` without data-dependent control flow, for ``torch.compile``.

    Every fallback of :func:`_solve` is computed for the whole batch and selected per sample
    by ``torch.where`` where eager mode would run it on the missed samples only: the same
    results (per sample, the same solves), at the cost of solving every fallback always.
    """
    pick = lambda mask, x, y: torch.where(mask[:, None], x, y)  # noqa: E731
    if prob.method == "explicit":
        u, found = _solve_explicit(prob)
        iterations = None
        ill = _ill_conditioned(prob)
        if ill is not None:
            u_2, _, ok_2 = _solve_general(prob)
            u, found = pick(ill, u_2, u), torch.where(ill, ok_2, found)
    else:
        u, iterations, found = _solve_general(prob)
        if _second_opinion_allowed(prob):
            u_2, ok_2 = _solve_explicit(prob)
            u = pick(~found & ok_2, u_2, u)
            found = found | ok_2
    u_r, iters_r = solve_relaxed(prob.H, prob.F, prob.A, prob.b)
    ok_r = torch.zeros_like(found)
    if prob.method == "explicit":
        u_2, _, ok_2 = _solve_general(prob)
        ok_r = _primal_ok(prob, u_r.detach()) & ok_2
        u_r = pick(ok_r, u_2, u_r)
    if iterations is not None:
        iterations = torch.where(found, iterations, iters_r)
    return pick(found, u, u_r), iterations, found | ok_r


def _ill_conditioned(prob: Problem) -> torch.Tensor | None:
    """``(N,)``: samples too ill-conditioned for the explicit method, or None (``H = I``).

    See :data:`EXPLICIT_MAX_COND`; one pass over ``H`` and ``H⁻¹``.
    """
    if prob.H_inv is None or prob.H is None or prob.well_conditioned:
        return None
    size = prob.H.detach().abs().flatten(1).amax(1)
    return size.mul_(prob.H_inv.abs().flatten(1).amax(1)) > EXPLICIT_MAX_COND


def _refuse_singular(prob: Problem, idx: torch.Tensor) -> None:
    """Raise ``ValueError`` if a sample ``idx`` has a numerically singular ``H``.

    See :data:`SINGULAR_COND`; the estimate is ``max|D H D| max|D⁻¹ H⁻¹ D⁻¹|``.
    """
    H, H_inv = prob.H.detach()[idx], prob.H_inv[idx]
    d = H.diagonal(0, -2, -1).rsqrt()
    scaled = (H * d[:, :, None] * d[:, None, :]).abs().flatten(1).amax(1)
    cond = scaled * (H_inv / d[:, :, None] / d[:, None, :]).abs().flatten(1).amax(1)
    bad = ~(cond <= SINGULAR_COND)
    if bool(bad.any()):
        i = int(idx[torch.nonzero(bad)[0, 0]])
        raise ValueError(
            "H must be positive definite to float64 accuracy: received a matrix with "
            f"condition number ~{float(cond[bad][0]):.1e} (after scaling its diagonal to one) "
            f"at leading index {_unravel(i, tuple(prob.batch_shape))}"
        )


def _second_opinion_allowed(prob: Problem) -> bool:
    """Whether the enumeration may re-solve samples of a ``general`` problem.

    Its KKT fallback holds ``candidates x m`` floats per sample (bounded here to 160 KB).
    """
    return num_candidates(prob.m, prob.q) * prob.m <= SECOND_OPINION_MAX


def _subset(prob: Problem, idx: torch.Tensor) -> Problem:
    """The samples ``idx`` of ``prob`` (same options)."""
    pick = lambda t: None if t is None else t[idx]  # noqa: E731
    return replace(
        prob,
        H=pick(prob.H),
        H_inv=pick(prob.H_inv),
        F=prob.F[idx],
        A=prob.A[idx],
        b=prob.b[idx],
        batch_shape=torch.Size([len(idx)]),
        u_scale=pick(prob.u_scale),
        b_scale=pick(prob.b_scale),
    )


def _solve_general(prob: Problem) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Interior point; ``found`` also requires ``A u <= b`` within :data:`FEASIBLE_TOL`."""
    Q = prob.H
    if Q is None:
        eye = torch.eye(prob.q, dtype=prob.F.dtype, device=prob.F.device)
        Q = eye.expand(prob.F.shape[0], prob.q, prob.q)
    # Unit rows (same solution): the interior point's residuals and steps are not invariant
    # to row scaling, and rows of very different norms stall it.
    with torch.no_grad():
        size = norm(prob.A)
        size = torch.where(size > 0, size, 1)
    A, b = prob.A / size[..., None], prob.b / size
    u, iterations, found = solve_interior(Q, prob.F, A, b)
    return u, iterations, found & _primal_ok(prob, u.detach())


def _solve_explicit(prob: Problem) -> tuple[torch.Tensor, torch.Tensor]:
    """Active-set enumeration; returns ``u (N, q)`` and ``found (N,)``.

    The fast dual selection is verified on ``u``: samples whose ``u`` is not primal feasible
    (the QP is infeasible, or a near-tie among nearly dual feasible sets) are selected again
    among the KKT points, which also decides feasibility.
    """
    u, found = ExplicitQP.apply(
        prob.H, prob.F, prob.A, prob.b, prob.H_inv, False, prob.zero_rows, prob.native
    )
    if torch.compiler.is_compiling():  # the KKT selection for all, kept where it is needed
        u_r, found_r = ExplicitQP.apply(prob.H, prob.F, prob.A, prob.b, prob.H_inv, True)
        return torch.where(found[:, None], u, u_r), found | found_r
    if not bool(found.all()):
        idx = torch.nonzero(~found)[:, 0]
        H, H_inv = (None if t is None else t[idx] for t in (prob.H, prob.H_inv))
        u_r, found_r = ExplicitQP.apply(H, prob.F[idx], prob.A[idx], prob.b[idx], H_inv, True)
        u = u.index_copy(0, idx, u_r)
        found = found.index_copy(0, idx, found_r)
    return u, found


def _row_scale(prob: Problem, u: torch.Tensor) -> torch.Tensor:
    """Per-row scale of the rounding errors of ``(A u - b)_j``, ``(N, m)``.

    ``|b_j| + |a_j| (|u| + |u_0|)`` with ``u_0 = -H⁻¹F`` the unconstrained optimum (the
    intermediate that ``u`` is computed from): an absolute floor in the problem's own units, so
    that ``b ≈ 0`` and ``u ≈ 0`` do not make the test purely relative, and only row ``j``'s own
    bound enters (a large ``|b|`` elsewhere does not widen it).
    """
    F = prob.F.detach()
    u0 = F if prob.H_inv is None else (prob.H_inv @ F[..., None])[..., 0]
    size = norm(u.detach()) + norm(u0)
    return prob.b.detach().abs() + norm(prob.A.detach()) * size[..., None]


def _violation(
    prob: Problem, u: torch.Tensor, idx: torch.Tensor | None = None
) -> torch.Tensor:
    """``max(0, A u - b)`` in the units of the caller's ``b``, ``(N, m)`` (or the rows ``idx``)."""
    A, b, scale = prob.A.detach(), prob.b.detach(), prob.b_scale
    if idx is not None:
        A, b, u = A[idx], b[idx], u[idx]
        scale = None if scale is None else scale[idx]
    slack = ((A @ u[..., None])[..., 0] - b).clamp(min=0)
    return slack if scale is None else slack * scale


def _primal_ok(prob: Problem, u: torch.Tensor) -> torch.Tensor:
    """``(N,)``: ``(A u - b)_j <= FEASIBLE_TOL * scale_j`` for every row (see ``_row_scale``)."""
    if prob.m == 0:
        return torch.ones_like(u[:, 0], dtype=torch.bool)
    slack = (prob.A.detach() @ u[..., None])[..., 0] - prob.b.detach()
    return (slack <= FEASIBLE_TOL * _row_scale(prob, u)).all(-1)


def _scaled_slack(prob: Problem, u: torch.Tensor) -> torch.Tensor:
    """``(A u - b)_j / (scale_j + tiny)``, shape ``(N, m)`` (see ``_row_scale``)."""
    slack = (prob.A.detach() @ u[..., None])[..., 0] - prob.b.detach()
    return slack / (_row_scale(prob, u) + torch.finfo(u.dtype).tiny)
