"""graph_qp: the same optimum and active set as solve_qp and quadprog, without branches."""

import numpy as np
import pytest
import torch
from qp_problems import (
    cbf_instances,
    degenerate_instances,
    infeasible_instances,
    reference_relaxed,
    reference_solve,
    strict_instances,
)

from abnet.qp import graph_qp, solve_qp
from abnet.qp._graph import _enumerate, _one_row

f64 = torch.float64
DEGENERATE = ["duplicate", "parallel", "band", "equality", "zero", "at_optimum", "scaled"]


def gen(seed):
    return torch.Generator().manual_seed(seed)


def _active(A, b, u, tol=1e-7):
    """Binding rows at ``u``: slack within ``tol`` of the row's own scale."""
    scale = b.abs() + A.norm(dim=-1) * (1 + u.norm(dim=-1, keepdim=True))
    return (A @ u[..., None])[..., 0] - b >= -tol * scale


def _random_qps(n, m, q, seed, with_h):
    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(n, m, q, generator=gen, dtype=f64)
    b = torch.randn(n, m, generator=gen, dtype=f64)
    F = 3 * torch.randn(n, q, generator=gen, dtype=f64)
    # a third infeasible: row 1 = -row 0 with b_0 + b_1 < 0 (m = 1: a zero row, b < 0)
    bad = torch.arange(n) % 3 == 0
    gap = 1.0 + torch.rand(int(bad.sum()), generator=gen, dtype=f64)
    if m == 1:
        A[bad, 0], b[bad, 0] = 0.0, -gap
    else:
        A[bad, 1], b[bad, 1] = -A[bad, 0], -b[bad, 0] - gap
    A[torch.arange(n) % 7 == 1, -1] = 0.0  # zero rows (infeasible where b < 0)
    H = None
    if with_h:
        L = torch.randn(n, q, q, generator=gen, dtype=f64)
        H = L @ L.mT + 0.5 * torch.eye(q, dtype=f64)
    return H, F, A, b


@pytest.mark.parametrize("with_h", [False, True])
@pytest.mark.parametrize("m", [1, 3])
def test_graph_qp_is_solve_qp_including_infeasible(with_h, m):
    H, F, A, b = _random_qps(600, m, 2, seed=m, with_h=with_h)
    u_ref, info = solve_qp(H, F, A, b, return_info=True)
    u, feasible = graph_qp(H, F, A, b)
    assert torch.equal(feasible, info.feasible)
    err = (u - u_ref).abs().amax(-1)
    assert (err[feasible] <= 1e-9 * (1 + u_ref[feasible].abs().amax(-1))).all()
    # least-violation controls: their penalty ρ ~ 1e6 leaves u determined to ~1e-8
    assert err[~feasible].max() <= 1e-6
    assert int((~feasible).sum()) >= 150 and int(info.active.any(-1).sum()) >= 150



@pytest.mark.parametrize("with_h", [False, True])
@pytest.mark.parametrize("q", [1, 2, 3])
def test_one_row_closed_form_is_the_enumeration(with_h, q):
    H, F, A, b = _random_qps(3000, 1, q, seed=10 + q, with_h=with_h)
    on_row = torch.arange(3000) % 5 == 2  # u0 exactly on the row's boundary
    b[on_row] = (A @ -F[..., None])[on_row, :, 0]
    H_inv = None if H is None else torch.linalg.inv(H)
    u, found = _one_row(H_inv, F, A[:, 0], b[:, 0])
    u_ref, found_ref = _enumerate(H_inv, F, A, b)
    assert torch.equal(found, found_ref)
    err = (u - u_ref).abs().amax(-1)
    assert (err <= 1e-12 * (1 + u_ref.abs().amax(-1))).all(), float(err.max())
    active = (A[:, 0] * u_ref).sum(-1) > b[:, 0] - 1e-9  # projected candidates were tested too
    assert 0 < int((found & ~on_row & active).sum()) and 0 < int(found.sum()) < 3000


# the least-violation enumeration over (u, s) runs for every sample: few rows only
@pytest.mark.parametrize("q, m", [(1, 3), (2, 1), (2, 2), (2, 4), (3, 3)])
def test_graph_qp_is_the_explicit_method_and_quadprog(q, m):
    H, F, A, b = cbf_instances(800, m, q, gen(40 + 10 * q + m))
    u, feasible = graph_qp(H, F, A, b)
    u_exp, info = solve_qp(H, F, A, b, method="explicit", return_info=True)
    assert bool(feasible.all()) and bool(info.feasible.all())
    torch.testing.assert_close(u, u_exp, atol=1e-9, rtol=0)
    active = _active(A, b, u)
    assert torch.equal(active, _active(A, b, u_exp))
    assert int(active.any(-1).sum()) >= 100  # constraints bind in many samples
    pytest.importorskip("quadprog")
    ref = reference_solve(H, F, A, b, simplify=False)
    assert np.abs(u.numpy() - ref).max() <= 1e-8


@pytest.mark.parametrize("k", [0, 1, 2])
def test_graph_qp_finds_the_known_active_set(k):
    H, F, A, b, u_star, lam = strict_instances(500, 2, 5, k, gen(60 + k))
    u, feasible = graph_qp(H, F, A, b)
    assert bool(feasible.all())
    assert torch.equal(_active(A, b, u), lam > 0)
    # without the explicit method's second selection, a pair of nearly opposite active rows
    # (|cos| > 0.999) may be solved as one row: u is then off by rounding of that pair
    a = A[:, :2] / A[:, :2].norm(dim=-1, keepdim=True)
    cos = (a[:, 0] * a[:, 1]).sum(-1)
    independent = cos.abs() <= 0.999 if k == 2 else torch.ones_like(feasible)
    torch.testing.assert_close(u[independent], u_star[independent], atol=1e-9, rtol=0)


@pytest.mark.parametrize("kind", DEGENERATE)
@pytest.mark.parametrize("q", [2, 3])
def test_graph_qp_on_degenerate_rows_is_quadprog(kind, q):
    pytest.importorskip("quadprog")
    H, F, A, b = degenerate_instances(kind, 300, gen(q), q=q)
    u, feasible = graph_qp(H, F, A, b)
    assert bool(feasible.all())
    assert np.abs(u.numpy() - reference_solve(H, F, A, b)).max() <= 1e-8
    torch.testing.assert_close(u, solve_qp(H, F, A, b, method="explicit"), atol=1e-8, rtol=0)


@pytest.mark.parametrize(("q", "m", "seed"), [(2, 4, 8), (1, 3, 13), (1, 4, 14), (2, 3, 23),
                                             (3, 4, 34), (3, 2, 32)])
def test_graph_qp_least_violation_is_the_elastic_problem(q, m, seed):
    # (before its independence test followed the rows' scale: 8, 29, 53 of 300 missed at
    # (q, m) = (2, 4), (1, 3), (1, 4), by up to 9.7)
    H, F, A, b = infeasible_instances(300, gen(seed), q=q, m=m)
    u, feasible = graph_qp(H, F, A, b)
    assert not bool(feasible.any())
    u_ref, info = solve_qp(H, F, A, b, return_info=True)
    assert not bool(info.feasible.any())
    torch.testing.assert_close(u, u_ref, atol=1e-6, rtol=0)
    pytest.importorskip("quadprog")
    assert np.abs(u.numpy() - reference_relaxed(H, F, A, b)).max() <= 1e-5


def test_graph_qp_float32_is_the_float64_answer_rounded():
    H, F, A, b = cbf_instances(400, 3, 2, gen(70))
    H, F, A, b = (t.float() for t in (H, F, A, b))
    u, feasible = graph_qp(H, F, A, b)
    u64, feasible64 = graph_qp(*(t.double() for t in (H, F, A, b)))
    assert u.dtype == torch.float32 and torch.equal(feasible, feasible64)
    assert torch.equal(u, u64.float())


@pytest.mark.parametrize("m", [1, 2, 3])
def test_a_control_that_is_not_finite_is_not_found(m):
    # finite inputs whose solution overflows (H = 1e-300 I, F = 1e300), and a NaN entry: the
    # graph has no checks, so its flag must not call such an answer feasible
    f64 = torch.float64
    H = torch.diag(torch.tensor([1e-300, 1e-300], dtype=f64))[None].expand(2, 2, 2)
    F = torch.tensor([[1e300, 1e300], [float("nan"), 1.0]], dtype=f64)
    A = torch.ones(2, m, 2, dtype=f64)
    b = torch.full((2, m), 1e308, dtype=f64)
    u, found = graph_qp(H, F, A, b)
    assert not bool(torch.isfinite(u).all(-1).any())
    assert not bool(found.any())
