"""Internals of the explicit method: the two selection modes, the closed-form helpers."""

import pytest
import torch
from qp_problems import cbf_instances, degenerate_instances, infeasible_instances, random_spd

from abnet.qp import solve_qp
from abnet.qp._check import check_inputs
from abnet.qp._explicit import ExplicitQP
from abnet.qp._linalg import dot, solve_leading

f64 = torch.float64


def gen(seed):
    return torch.Generator().manual_seed(seed)


def _explicit(H, F, A, b, check_primal):
    prob = check_inputs(H, F, A, b, "explicit", "relax")
    return ExplicitQP.apply(prob.H, prob.F, prob.A, prob.b, prob.H_inv, check_primal)


@pytest.mark.parametrize("q,m", [(2, 1), (2, 4), (2, 8), (3, 6)])
def test_dual_selection_matches_kkt_selection(q, m):
    # The fast path (largest dual objective among dual feasible sets, verified on u) and the
    # robust path (smallest objective among KKT points) must give the same u on feasible QPs.
    H, F, A, b = cbf_instances(800, m, q, gen(100 + m))
    u_dual, ok_dual = _explicit(H, F, A, b, False)
    u_kkt, ok_kkt = _explicit(H, F, A, b, True)
    assert bool(ok_kkt.all())
    # the verification may reject a few samples (then solve_qp re-selects), but not many
    assert float(ok_dual.double().mean()) >= 0.99
    torch.testing.assert_close(u_dual[ok_dual], u_kkt[ok_dual], atol=1e-10, rtol=0)


@pytest.mark.parametrize("kind", ["duplicate", "parallel", "zero", "at_optimum"])
def test_dual_selection_on_degenerate_rows(kind):
    H, F, A, b = degenerate_instances(kind, 300, gen(7))
    u_dual, ok_dual = _explicit(H, F, A, b, False)
    u_kkt, ok_kkt = _explicit(H, F, A, b, True)
    assert bool(ok_kkt.all()) and bool(ok_dual.any())
    torch.testing.assert_close(u_dual[ok_dual], u_kkt[ok_dual], atol=1e-9, rtol=0)


@pytest.mark.parametrize("m", [2, 4])
def test_zero_row_flag_and_the_unmasked_small_path(m):
    # check_inputs says whether A has a zero row; without one the small path skips the
    # zero-row masking, which must change neither u, found nor any gradient.
    H, F, A, b = cbf_instances(400, m, 2, gen(21 + m))
    F, A, b = (t.requires_grad_() for t in (F, A, b))
    prob = check_inputs(H, F, A, b, "explicit", "relax")
    assert prob.zero_rows is False
    outs = []
    for zero_rows in (True, False):
        u, ok = ExplicitQP.apply(prob.H, prob.F, prob.A, prob.b, prob.H_inv, False, zero_rows)
        grads = torch.autograd.grad((u * torch.arange(1.0, 3.0, dtype=f64)).sum(), (F, A, b))
        outs.append((u, ok, grads))
    (u_m, ok_m, g_m), (u_f, ok_f, g_f) = outs
    assert torch.equal(ok_m, ok_f) and float(ok_f.double().mean()) >= 0.99
    torch.testing.assert_close(u_f, u_m, atol=1e-12, rtol=0)
    for a, c in zip(g_f, g_m, strict=True):
        torch.testing.assert_close(a, c, atol=1e-10, rtol=0)
    A0, b0 = A.detach().clone(), b.detach().clone()
    A0[:7, 1], b0[:7, 1] = 0.0, 1.0  # a zero row (0 <= b) in a few samples
    assert check_inputs(H, F.detach(), A0, b0, "explicit", "relax").zero_rows is True
    assert check_inputs(H.float(), F.detach().float(), A0.float(), b0.float(), "explicit",
                        "relax").zero_rows is True


def test_verification_flags_infeasible_qps():
    H, F, A, b = infeasible_instances(200, gen(8))
    _, ok_dual = _explicit(H, F, A, b, False)
    _, ok_kkt = _explicit(H, F, A, b, True)
    assert not bool(ok_dual.any()) and not bool(ok_kkt.any())


def test_gradcheck_no_constraints_with_hessian():
    H = random_spd(3, 2, gen(9)).requires_grad_()
    F = torch.randn(3, 2, generator=gen(10), dtype=f64, requires_grad=True)
    A, b = H.new_zeros(3, 0, 2), H.new_zeros(3, 0)
    assert torch.autograd.gradcheck(lambda H, F: solve_qp(H, F, A, b, method="explicit"), (H, F))


def test_second_derivatives_are_refused():
    H, F, A, b = cbf_instances(4, 3, 2, gen(11))
    F.requires_grad_()
    u = solve_qp(H, F, A, b, method="explicit")
    (g,) = torch.autograd.grad((u**2).sum(), F, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        g.sum().backward()


@pytest.mark.parametrize("k", [0, 1, 2, 3, 4])
def test_solve_leading_matches_linalg(k):
    X = torch.randn(5, 7, k, k + 2, generator=gen(k), dtype=f64)
    M = X @ X.mT  # (5, 7, k, k) SPD
    r = torch.randn(5, 7, k, generator=gen(20 + k), dtype=f64)
    x, ratio = solve_leading(M.permute(2, 3, 0, 1), r.permute(2, 0, 1))
    expected = torch.linalg.solve(M, r[..., None])[..., 0] if k else r
    torch.testing.assert_close(x.permute(1, 2, 0), expected, atol=1e-10, rtol=1e-10)
    diag = torch.diagonal(M, dim1=-2, dim2=-1).prod(-1)
    ratio_ref = torch.linalg.det(M) / diag if k else torch.ones(5, 7, dtype=f64)
    torch.testing.assert_close(ratio, ratio_ref, atol=1e-12, rtol=1e-10)
    assert bool((ratio > 0).all() & (ratio <= 1 + 1e-12).all())


def test_solve_leading_flags_singular_pair():
    M = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=f64)[..., None]
    _, ratio = solve_leading(M, torch.ones(2, 1, dtype=f64))
    assert float(ratio.abs().max()) == 0.0


def test_dot_matches_sum():
    x = torch.randn(4, 1, 3, 6, generator=gen(30), dtype=f64)
    y = torch.randn(5, 3, 6, generator=gen(31), dtype=f64)
    torch.testing.assert_close(dot(x, y, 2), (x * y).sum(2))
    torch.testing.assert_close(dot(x, y, -2), (x * y).sum(-2))
    empty = torch.zeros(2, 0, 3, dtype=f64)
    assert torch.equal(dot(empty, empty, 1), torch.zeros(2, 3, dtype=f64))


def test_single_row_closed_form_values_and_gradients():
    # m = 1 takes a closed form (projection onto one half-space) instead of the enumeration:
    # compare values and all four gradients with the general method, and gradcheck it.
    H, F, A, b = cbf_instances(400, 1, 2, gen(31))
    leaves = {}
    for method in ("explicit", "general"):
        ts = [t.clone().requires_grad_() for t in (H, F, A, b)]
        u, info = solve_qp(*ts, method=method, return_info=True)
        c = torch.randn(u.shape, generator=gen(32), dtype=f64)
        (u * c).sum().backward()
        leaves[method] = (u.detach(), info.active, [t.grad for t in ts])
    (u_e, act_e, g_e), (u_g, act_g, g_g) = leaves["explicit"], leaves["general"]
    assert 50 <= int(act_e.sum()) <= 350  # both active and inactive instances occur
    torch.testing.assert_close(u_e, u_g, atol=1e-9, rtol=0)
    assert torch.equal(act_e, act_g)
    for ge, gg in zip(g_e, g_g, strict=True):
        torch.testing.assert_close(ge, gg, atol=1e-7, rtol=1e-7)
    sub = [t[:6].clone().requires_grad_() for t in (H, F, A, b)]
    sym = lambda h, f, a, bb: solve_qp(0.5 * (h + h.mT), f, a, bb, method="explicit")  # noqa: E731
    assert torch.autograd.gradcheck(sym, sub)
