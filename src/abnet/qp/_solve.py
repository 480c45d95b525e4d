"""``solve_qp``: the one entry point of :mod:`abnet.qp`."""

from __future__ import annotations

from typing import Literal, overload

import torch

from .._errors import InfeasibleQPError
from ._check import Problem, _unravel, check_inputs
from ._explicit import ExplicitQP
from ._info import QPInfo
from ._interior import solve_interior, solve_relaxed
from ._linalg import norm

# Relative tolerance of A u <= b for calling a relaxed (least-violation) solution feasible.
FEASIBLE_TOL = {torch.float32: 1e-4, torch.float64: 1e-7}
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
    (float32 or float64, CPU or CUDA). Gradients flow to ``H``, ``F``, ``A`` and ``b``.

    Methods:
        ``"explicit"``: exact solution by enumerating every active set of at most ``q`` rows and
        solving its KKT system in closed form for the whole batch; the backward pass is one
        small batched solve on the selected active set (first derivatives only). Exact for
        any ``m`` (cost grows with ``sum_{k<=q} C(m, k)``).
        ``"general"``: batched primal-dual interior point (Mehrotra predictor-corrector, in
        float64, finished by an exact solve on the identified active set) with an implicit-KKT
        backward pass; tested to 1e-6 against quadprog (typically ~1e-12; degenerate problems
        with weakly active constraints are the least accurate).
        ``"auto"``: ``"explicit"`` when there are at most 64 candidate active sets (q = 2:
        m <= 10; q = 3: m <= 7), else ``"general"``. The choice never depends on grad mode.

    Infeasible QPs are never silent. With ``on_infeasible="relax"`` their solution is the
    least-violation control ``min ½uᵀHu + Fᵀu + ρ(1ᵀs + ½|s|²) s.t. Au <= b + s, s >= 0`` with
    ``ρ = 1e6 (1 + |H|_F + |F|)`` per sample, computed for the infeasible samples only, and
    ``info.feasible`` is False there; ``on_infeasible="raise"`` raises
    :class:`abnet.InfeasibleQPError` listing their leading indices and least violations.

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
        ValueError: inconsistent shapes, mixed devices, NaN/Inf, ``H`` not symmetric positive
            definite, unknown ``method``/``on_infeasible``.
        InfeasibleQPError: some QP is infeasible and ``on_infeasible="raise"``.

    Example:
        >>> import torch
        >>> A = torch.tensor([[1.0, 1.0]]); b = torch.tensor([1.0])
        >>> solve_qp(None, torch.tensor([-2.0, -2.0]), A, b)
        tensor([0.5000, 0.5000])
    """
    prob = check_inputs(H, F, A, b, method, on_infeasible)
    if prob.method == "explicit":
        u, found = _solve_explicit(prob)
        iterations = None
    else:
        Q = prob.H
        if Q is None:
            eye = torch.eye(prob.q, dtype=prob.F.dtype, device=prob.F.device)
            Q = eye.expand(prob.F.shape[0], prob.q, prob.q)
        u, iterations, found = solve_interior(Q, prob.F, prob.A, prob.b)
        found = found & (_scaled_slack(prob, u.detach()) <= FEASIBLE_TOL[u.dtype]).all(-1)

    feasible = found
    if not bool(found.all()):
        idx = torch.nonzero(~found)[:, 0]
        H_r = None if prob.H is None else prob.H[idx]
        u_r, iters_r = solve_relaxed(H_r, prob.F[idx], prob.A[idx], prob.b[idx])
        u = u.index_copy(0, idx, u_r)
        if iterations is not None:
            iterations = iterations.index_copy(0, idx, iters_r)
        # A relaxed solution with (numerically) zero violation means the QP was feasible after
        # all and the penalty was exact.
        scaled = _scaled_slack(prob, u)
        feasible = found | (scaled <= FEASIBLE_TOL[u.dtype]).all(-1)

    shape = prob.batch_shape
    if prob.on_infeasible == "raise" and not bool(feasible.all()):
        bad = torch.nonzero(~feasible)[:, 0]
        slack = (prob.A[bad] @ u[bad, :, None].detach())[..., 0] - prob.b[bad]
        raise InfeasibleQPError(
            tuple(_unravel(i, tuple(shape)) for i in bad.tolist()),
            tuple(slack.detach().clamp(min=0).amax(-1).tolist()),
        )
    u = u.reshape(*shape, prob.q)
    if not return_info:
        return u
    with torch.no_grad():
        flat_u = u.reshape(-1, prob.q)
        slack = (prob.A @ flat_u[..., None])[..., 0] - prob.b
        max_violation = slack.clamp(min=0).amax(-1) if prob.m else slack.new_zeros(len(flat_u))
        active = _scaled_slack(prob, flat_u, slack) >= -ACTIVE_TOL[u.dtype]
    info = QPInfo(
        feasible=feasible.reshape(shape),
        max_violation=max_violation.reshape(shape),
        active=active.reshape(*shape, prob.m),
        iterations=None if iterations is None else iterations.reshape(shape),
        method=prob.method,
    )
    return u, info


def _solve_explicit(prob: Problem) -> tuple[torch.Tensor, torch.Tensor]:
    """Active-set enumeration; returns ``u (N, q)`` and ``found (N,)``.

    The fast dual selection is verified on ``u``: samples whose ``u`` is not primal feasible
    (the QP is infeasible, or a near-tie among nearly dual feasible sets) are selected again
    among the KKT points, which also decides feasibility.
    """
    u, found = ExplicitQP.apply(prob.H, prob.F, prob.A, prob.b, prob.H_inv, False)
    if not bool(found.all()):
        idx = torch.nonzero(~found)[:, 0]
        H, H_inv = (None if t is None else t[idx] for t in (prob.H, prob.H_inv))
        u_r, found_r = ExplicitQP.apply(H, prob.F[idx], prob.A[idx], prob.b[idx], H_inv, True)
        u = u.index_copy(0, idx, u_r)
        found = found.index_copy(0, idx, found_r)
    return u, found


def _scaled_slack(
    prob: Problem, u: torch.Tensor, slack: torch.Tensor | None = None
) -> torch.Tensor:
    """``(A u - b)_j / (|b_j| + |a_j| |u| + tiny)``, shape ``(N, m)``."""
    A, b = prob.A.detach(), prob.b.detach()
    u = u.detach()
    if slack is None:
        slack = (A @ u[..., None])[..., 0] - b
    scale = b.abs() + norm(A) * norm(u)[..., None] + torch.finfo(u.dtype).tiny
    return slack / scale
