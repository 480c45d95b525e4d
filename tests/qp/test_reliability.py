"""Hard cases of solve_qp: degenerate backward passes, float32, tolerances, extreme scales."""

import math

import numpy as np
import pytest
import torch
from qp_problems import (
    cbf_instances,
    infeasible_instances,
    random_spd,
    reference_solve,
    strict_instances,
)

from abnet._errors import InfeasibleQPError
from abnet.qp import solve_qp

f64 = torch.float64


def gen(seed):
    return torch.Generator().manual_seed(seed)


def grads(H, F, A, b, method, c):
    """``u`` and the gradients of ``(c * u).sum()`` with respect to ``H, F, A, b``."""
    leaves = [t.clone().requires_grad_() for t in (H, F, A, b)]
    u = solve_qp(*leaves, method=method)
    (u * c).sum().backward()
    return u.detach(), [t.grad for t in leaves]


# ---------------------------------------------------------------- general backward


def test_general_backward_with_a_relaxed_sample():
    # One infeasible sample in the batch: its interior-point node stays in the graph (its
    # output is replaced by the least-violation control); the backward must stay finite and
    # leave the feasible samples' gradients as they are alone.
    H, F, A, b = cbf_instances(6, 4, 2, gen(1))
    Hi, Fi, Ai, bi = infeasible_instances(6, gen(2))
    H[2], F[2], A[2], b[2] = Hi[2], Fi[2], Ai[2], bi[2]
    c = torch.randn(6, 2, generator=gen(3), dtype=f64)
    _, g_all = grads(H, F, A, b, "general", c)
    keep = [0, 1, 3, 4, 5]
    _, g_ok = grads(H[keep], F[keep], A[keep], b[keep], "general", c[keep])
    for full, alone in zip(g_all, g_ok, strict=True):
        assert bool(torch.isfinite(full).all())
        torch.testing.assert_close(full[keep], alone, atol=1e-8, rtol=1e-7)


def dependent_problem(kind, n=4, seed=4):
    """q = 2, m = 4; row 0 active with λ in [0.5, 1.5] (others inactive) and row 1 dependent
    on it: ``duplicate`` (row 1 = row 0), ``equality`` (row 1 = -row 0, b_1 = -b_0) or
    ``zero`` (row 1 = 0, b_1 = 0)."""
    g = gen(seed)
    H = random_spd(n, 2, g)
    A = torch.randn(n, 4, 2, generator=g, dtype=f64)
    u = torch.randn(n, 2, generator=g, dtype=f64)
    b = (A @ u[..., None])[..., 0] + torch.cat((torch.zeros(n, 2), 0.5 + torch.rand(n, 2)), -1)
    lam = 0.5 + torch.rand(n, generator=g, dtype=f64)
    F = -(H @ u[..., None])[..., 0] - lam[:, None] * A[:, 0]
    if kind == "duplicate":
        A[:, 1], b[:, 1] = A[:, 0], b[:, 0]
    elif kind == "equality":
        A[:, 1], b[:, 1] = -A[:, 0], -b[:, 0]
    else:
        A[:, 1], b[:, 1] = 0.0, 0.0
    return H, F, A, b, u


@pytest.mark.parametrize("kind", ["duplicate", "equality", "zero"])
def test_general_backward_on_dependent_active_rows(kind):
    H, F, A, b, u_star = dependent_problem(kind)
    c = torch.randn(4, 2, generator=gen(5), dtype=f64)
    u_g, (gH, gF, gA, gb) = grads(H, F, A, b, "general", c)
    u_e, (eH, eF, eA, eb) = grads(H, F, A, b, "explicit", c)
    torch.testing.assert_close(u_g, u_star, atol=1e-7, rtol=0)
    for t in (gH, gF, gA, gb):
        assert bool(torch.isfinite(t).all())
    # u is differentiable in H, F and the independent rows; the pair shares b's derivative
    # along the direction that moves both bounds together (e_0 + e_1 for a duplicate).
    torch.testing.assert_close(gH, eH, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(gF, eF, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(gA[:, 2:], eA[:, 2:], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(gb[:, 2:], eb[:, 2:], atol=1e-6, rtol=1e-6)
    if kind == "duplicate":
        torch.testing.assert_close(gb[:, 0] + gb[:, 1], eb[:, 0] + eb[:, 1], atol=1e-6, rtol=0)
    elif kind == "equality":
        torch.testing.assert_close(gb[:, 0] - gb[:, 1], eb[:, 0] - eb[:, 1], atol=1e-6, rtol=0)
    else:
        torch.testing.assert_close(gb[:, 0], eb[:, 0], atol=1e-6, rtol=0)

    def fn(H, F):
        return solve_qp(0.5 * (H + H.mT), F, A[:2], b[:2], method="general")

    leaves = (H[:2].clone().requires_grad_(), F[:2].clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, leaves, atol=1e-6)


# ---------------------------------------------------------------- float32


def lp_margin(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``max_u min_j (b_j - a_j·u)`` (capped at 1) per QP: < 0 exactly when it is infeasible."""
    from scipy.optimize import linprog

    out = []
    for Ai, bi in zip(A, b, strict=True):
        m, q = Ai.shape
        cost = np.zeros(q + 1)
        cost[-1] = -1.0
        res = linprog(cost, A_ub=np.hstack([Ai, np.ones((m, 1))]), b_ub=bi,
                      bounds=[(None, None)] * q + [(None, 1.0)])
        out.append(-res.fun)
    return np.array(out)


@pytest.mark.parametrize("method", ["explicit", "general"])
@pytest.mark.parametrize("dtype,q,m,n", [(torch.float32, 2, 4, 5000), (f64, 3, 6, 3000)])
def test_feasibility_verdict_matches_an_lp(method, dtype, q, m, n):
    # random QPs, about half of them infeasible; the verdict is checked against an LP on the
    # same (rounded) data: no infeasible QP reported feasible (float32 did, with max_violation
    # up to 101), no feasible one with an interior reported infeasible (the interior point
    # stalls on some with |u*| ~ 1e4, whose multipliers exceed the relaxation weight)
    g = gen(1 if dtype == torch.float32 else q * 100 + m)
    H = random_spd(n, q, g)
    F = torch.randn(n, q, generator=g, dtype=f64)
    A = torch.randn(n, m, q, generator=g, dtype=f64)
    b = torch.randn(n, m, generator=g, dtype=f64) - 1.0
    H, F, A, b = (t.to(dtype) for t in (H, F, A, b))
    u, info = solve_qp(H, F, A, b, method=method, return_info=True)
    margin = lp_margin(A.double().numpy(), b.double().numpy())
    assert 0.3 * n <= int((margin < 0).sum()) <= 0.7 * n
    feasible = info.feasible.numpy()
    assert not bool((feasible & (margin < -1e-5)).any())
    assert not bool((~feasible & (margin > 1e-5)).any())
    # and the record never contradicts itself: feasible means a small violation at u
    scale = b.abs() + A.norm(dim=-1) * u.norm(dim=-1, keepdim=True)
    viol = (A.double() @ u.double()[..., None])[..., 0] - b.double()
    assert bool((viol[info.feasible] <= 1e-6 * (1 + scale[info.feasible].double())).all())
    with pytest.raises(InfeasibleQPError):
        solve_qp(H, F, A, b, method=method, on_infeasible="raise")


def narrow_wedges(n, gen_, degrees=1.0):
    """Two rows ``degrees`` apart whose apex or edges bind; a third row inactive."""
    theta = torch.rand(n, generator=gen_, dtype=f64) * 2 * math.pi
    d = math.radians(degrees)
    rows = [torch.stack((torch.cos(theta + s), torch.sin(theta + s)), -1) for s in (0, d)]
    apex = torch.randn(n, 2, generator=gen_, dtype=f64)
    A = torch.stack(rows + [-rows[0]], 1)
    b = (A @ apex[..., None])[..., 0] + torch.tensor([0.0, 0.0, 5.0], dtype=f64)
    # reference controls outside the wedge, beyond the apex or beside it
    mid = torch.stack((torch.cos(theta + d / 2), torch.sin(theta + d / 2)), -1)
    side = torch.stack((-mid[:, 1], mid[:, 0]), -1)
    spread = 4 * torch.rand(n, 1, generator=gen_, dtype=f64) - 2
    u_ref = apex + (1 + 2 * torch.rand(n, 1, generator=gen_, dtype=f64)) * mid + spread * side
    H = random_spd(n, 2, gen_)
    F = -(H @ u_ref[..., None])[..., 0]
    return H, F, A, b


@pytest.mark.parametrize("family", ["wedge", "cbf"])
@pytest.mark.parametrize("method", ["explicit", "general"])
def test_float32_relative_error(family, method):
    pytest.importorskip("quadprog")
    if family == "wedge":
        problem = narrow_wedges(2000, gen(6))
    else:
        problem = cbf_instances(2000, 6, 2, gen(7))
    H, F, A, b = (t.float() for t in problem)
    u, info = solve_qp(H, F, A, b, method=method, return_info=True)
    assert u.dtype == torch.float32 and bool(info.feasible.all())
    # the reference solves the float32 data exactly (in float64)
    ref = reference_solve(*(t.double() for t in (H, F, A, b)), simplify=False)
    err = np.abs(u.double().numpy() - ref).max(-1) / np.abs(ref).max(-1)
    assert err.max() <= 1e-5, f"max relative error {err.max():.3g}"


# ---------------------------------------------------------------- relaxed path accuracy


def ill_conditioned_sets(n_draw=20000, seed=0):
    """q = 5, m = 8, cond(H) = 1e5, five active rows whose reduced KKT matrix has a Hadamard
    ratio below 1e-12; returns ``(H, F, A, b, u_star)`` for those draws."""
    q, m, k = 5, 8, 5
    H, F, A, b, u, _ = strict_instances(n_draw, q, m, k, gen(seed), cond=1e5)
    M = A[:, :k] @ torch.linalg.inv(H) @ A[:, :k].mT
    ratio = torch.linalg.det(M) / torch.diagonal(M, dim1=-2, dim2=-1).prod(-1)
    pick = ratio < 1e-12
    return H[pick], F[pick], A[pick], b[pick], u[pick]


def test_explicit_ill_conditioned_active_sets_solved_or_flagged():
    H, F, A, b, u_star = ill_conditioned_sets()
    assert len(u_star) >= 300
    u, info = solve_qp(H, F, A, b, method="explicit", return_info=True)
    err = (u - u_star).abs().amax(-1) / (1 + u_star.abs().amax(-1))
    assert float(err[info.feasible].max()) <= 1e-8
    assert float(info.feasible.double().mean()) >= 0.99


@pytest.mark.parametrize("degrees", [1.1, 0.2])
def test_general_wedge_with_apex_at_zero(degrees):
    # a·u <= 0 for two rows a few tenths of a degree apart: the optimum is the apex u* = 0
    H, F, A, b = narrow_wedges(500, gen(8), degrees)
    b = torch.tensor([0.0, 0.0, 5.0], dtype=f64).expand(500, 3)
    F = -(A[:, 0] + A[:, 1])  # stationarity at u = 0 with λ_0 = λ_1 = 1
    u, info = solve_qp(H, F, A, b, method="general", return_info=True)
    assert bool(info.feasible.all())
    assert float(u.abs().max()) <= 1e-8


# ---------------------------------------------------------------- tolerances


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_apex_at_origin_b_zero(method):
    # b = 0 and u* = 0 (F = -Aᵀλ, λ > 0): slacks are round-off, ~1e-17, which a purely
    # relative test rejects
    g = gen(9)
    n = 2000
    H = random_spd(n, 2, g)
    A = torch.randn(n, 3, 2, generator=g, dtype=f64)
    b = torch.zeros(n, 3, dtype=f64)
    F = -(A.mT @ torch.rand(n, 3, 1, generator=g, dtype=f64))[..., 0]
    u, info = solve_qp(H, F, A, b, method=method, return_info=True)
    assert bool(info.feasible.all())
    assert float(u.abs().max()) <= 1e-8
    if method == "general":
        assert int(info.iterations.max()) <= 30  # never the (slower) relaxed solve


@pytest.mark.parametrize("method", ["explicit", "general"])
@pytest.mark.parametrize("case", ["zero_row", "band"])
def test_large_bound_elsewhere_does_not_hide_infeasibility(method, case):
    # row 3 has b = 1e12; rows 0-1 are infeasible by 1e-4 (an empty band, or 0 <= -1e-4)
    A = torch.tensor([[1.0, 0.5], [-1.0, -0.5], [0.0, 1.0], [1.0, 1.0]], dtype=f64)
    b = torch.tensor([1.0, -1.0 - 1e-4, 2.0, 1e12], dtype=f64)
    if case == "zero_row":
        A[1], b[1] = 0.0, -1e-4
    F = torch.tensor([-3.0, 0.5], dtype=f64)
    u, info = solve_qp(None, F, A, b, method=method, return_info=True)
    assert not bool(info.feasible)
    assert float(info.max_violation) >= 0.5e-4
    with pytest.raises(InfeasibleQPError):
        solve_qp(None, F, A, b, method=method, on_infeasible="raise")


# ---------------------------------------------------------------- extreme magnitudes


@pytest.mark.parametrize("method", ["explicit", "general"])
@pytest.mark.parametrize("dtype,big", [(f64, 1e200), (f64, 1e-200), (torch.float32, 1e20)])
def test_extreme_magnitudes_are_solved(method, dtype, big):
    # rows scaled by `big` and a whole problem scaled by `big`: same answers as unscaled
    H, F, A, b = cbf_instances(50, 4, 2, gen(10))
    u_ref = solve_qp(H, F, A, b, method=method)
    scale = torch.ones(4, dtype=f64)
    scale[1] = big
    args = (H, F, A * scale[:, None], b * scale)
    u, info = solve_qp(*(t.to(dtype) for t in args), method=method, return_info=True)
    assert bool(info.feasible.all()) and bool(torch.isfinite(u).all())
    tol = 1e-9 if dtype == f64 else 1e-5
    torch.testing.assert_close(u.double(), u_ref, atol=tol * (1 + float(u_ref.abs().max())), rtol=0)
    if dtype == f64:
        # the whole problem in other units: u scales with F and b
        u_big = solve_qp(H, F * big, A, b * big, method=method)
        torch.testing.assert_close(u_big / big, u_ref, atol=1e-9, rtol=1e-9)
        leaves = [t.clone().requires_grad_() for t in (H * big, F * big, A, b * big)]
        solve_qp(*leaves, method=method).sum().backward()
        assert all(bool(torch.isfinite(t.grad).all()) for t in leaves)


def test_extreme_entry_with_zero_feasible():
    # the audit's shape: u = 0 is feasible and optimal, one entry is 1e200
    A = torch.tensor([[1e200, 0.0], [0.0, 1.0]], dtype=f64)
    b = torch.tensor([0.0, 0.0], dtype=f64)
    F = torch.tensor([-1.0, -1.0], dtype=f64)
    u, info = solve_qp(None, F, A, b, return_info=True)
    assert bool(info.feasible)
    torch.testing.assert_close(u, torch.zeros(2, dtype=f64), atol=1e-12, rtol=0)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_extreme_infeasible_reports_violation_in_caller_units(method):
    # 1e200 x1 <= 1e200 and 1e200 x1 >= 2e200: the least violation is 0.5e200 per row
    A = torch.tensor([[1e200, 0.0], [-1e200, 0.0]], dtype=f64)
    b = torch.tensor([1e200, -2e200], dtype=f64)
    F = torch.zeros(2, dtype=f64)
    u, info = solve_qp(None, F, A, b, method=method, return_info=True)
    assert not bool(info.feasible)
    torch.testing.assert_close(u, torch.tensor([1.5, 0.0], dtype=f64), atol=1e-6, rtol=0)
    assert abs(float(info.max_violation) / 0.5e200 - 1) <= 1e-5  # (the ρ-weighted optimum)
    with pytest.raises(InfeasibleQPError) as err:
        solve_qp(None, F, A, b, method=method, on_infeasible="raise")
    assert abs(err.value.max_violation[0] / 0.5e200 - 1) <= 1e-5
