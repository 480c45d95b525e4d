"""solve_qp's small-problem path (abnet/qp/_fast.py) against the general path and finite
differences.

The general path (``check_inputs`` -> ``ExplicitQP``, the compiled or the tensor code) is the
reference: the fused C call must give the same controls and gradients on random, broadcast,
float32 and degenerate problems, decline whatever the general path refuses, rescales or
re-selects (which then gives its own answer or error), and its gradients must match central
finite differences.
"""

import pytest
import torch
from qp_problems import cbf_instances, degenerate_instances, infeasible_instances

from abnet import InfeasibleQPError
from abnet.qp import _fast, _native, _op, solve_qp
from abnet.qp._solve import _solve_qp

f64 = torch.float64

pytestmark = pytest.mark.skipif(_native.library() is None, reason="no C compiler")
OP_NODE = "torch::autograd::CppNode<abnet_qp::FastQP>"


@pytest.fixture(autouse=True, params=["operator", "python"])
def backend(request, monkeypatch):
    """Every test twice: through the C++ operator (_op.py) and through the Python node."""
    if request.param == "operator":
        if _op.operator() is None:
            pytest.skip("no C++ compiler for the operator")
    else:
        monkeypatch.setattr(_op, "operator", lambda build=True: None)
    return request.param


def gen(seed):
    return torch.Generator().manual_seed(seed)


def _grads(solve, H, F, A, b):
    leaves = [None if t is None else t.clone().requires_grad_() for t in (H, F, A, b)]
    u = solve(*leaves)
    weights = torch.cos(torch.arange(u.numel(), dtype=u.dtype)).view_as(u)
    grads = torch.autograd.grad((u * weights).sum(), [t for t in leaves if t is not None])
    return u.detach(), grads


def _fast_solve(H, F, A, b):
    u = _fast.solve(H, F, A, b, "explicit", "relax")
    assert u is not None, "the small-problem path declined"
    return u


def _general(H, F, A, b):
    return _solve_qp(H, F, A, b, "explicit", "relax", False)


def _assert_same(fast, general, rtol=1e-12):
    (u_f, g_f), (u_g, g_g) = fast, general
    assert u_f.dtype == u_g.dtype and u_f.shape == u_g.shape
    torch.testing.assert_close(u_f, u_g, rtol=rtol, atol=rtol)
    for a, b in zip(g_f, g_g, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * (1 + float(b.abs().max())))


@pytest.mark.parametrize("q,m", [(1, 1), (1, 3), (2, 1), (2, 2), (2, 4), (2, 9)])
@pytest.mark.parametrize("n", [1, 8, 300])
@pytest.mark.parametrize("identity", [False, True])
def test_fast_path_matches_general_path(q, m, n, identity):
    H, F, A, b = cbf_instances(n, m, q, gen(100 * m + 10 * q + n))
    H = None if identity else H
    _assert_same(_grads(_fast_solve, H, F, A, b), _grads(_general, H, F, A, b))


def test_solve_qp_takes_the_fast_path_and_returns_the_same(backend):
    H, F, A, b = cbf_instances(5, 3, 2, gen(1))
    u = solve_qp(H, F, A, b)
    assert type(u.grad_fn).__name__ != "ExplicitQPBackward"
    assert torch.equal(u, _fast_solve(H, F, A, b))
    leaf = F.clone().requires_grad_()
    node = solve_qp(H, leaf, A, b).grad_fn
    if backend == "operator":
        assert node.name() == OP_NODE
    else:
        assert type(node).__name__ == "FastQPBackward"


def test_a_negated_view_is_read_as_its_values():
    # torch._neg_view shares memory with a negation flag: read raw, its data would be -F
    H, F, A, b = cbf_instances(5, 3, 2, gen(14))
    torch.testing.assert_close(solve_qp(H, torch._neg_view(F), A, b), solve_qp(H, -F, A, b),
                               rtol=1e-12, atol=1e-12)


def test_second_derivatives_are_refused():
    H, F, A, b = cbf_instances(4, 3, 2, gen(11))
    F = F.clone().requires_grad_()
    u = solve_qp(H, F, A, b, method="explicit")
    (g,) = torch.autograd.grad((u**2).sum(), F, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        g.sum().backward()


def test_broadcast_leading_dimensions_sum_their_gradients():
    # as an ABNet at batch 1: A shared by the heads (1, m, q), b and F per head (h, 1, ...)
    H, F, A, b = cbf_instances(4, 3, 2, gen(2))
    F, b, A = F.view(4, 1, 2), b.view(4, 1, 3), A[:1]
    fast, general = _grads(_fast_solve, None, F, A, b), _grads(_general, None, F, A, b)
    assert fast[1][1].shape == (1, 3, 2)
    _assert_same(fast, general)
    H = H[:1]  # (1, q, q) broadcast over the heads
    _assert_same(_grads(_fast_solve, H, F, A, b), _grads(_general, H, F, A, b))
    # a broadcast that is not one stride per tensor: declined, and solve_qp still answers
    H, F, A, b = cbf_instances(12, 3, 2, gen(3))
    F, b, A = F.view(4, 3, 2), b.view(4, 3, 3), A[:3]
    assert _fast.solve(None, F, A, b, "explicit", "relax") is None
    _assert_same(_grads(lambda *t: solve_qp(*t), None, F, A, b),
                 _grads(_general, None, F, A, b))


def test_non_contiguous_inputs():
    H, F, A, b = cbf_instances(6, 4, 2, gen(3))
    A_t = A.mT.contiguous().mT  # (N, m, q) with a transposed layout: declined, not misread
    assert _fast.solve(None, F, A_t, b, "explicit", "relax") is None
    F_s = torch.stack((F, F), 1)[:, 0]  # strided batch, contiguous rows
    _assert_same(_grads(_fast_solve, H, F_s, A, b), _grads(_general, H, F_s, A, b))


def test_float32_inputs_give_the_general_paths_float32_answer():
    H, F, A, b = (t.float() for t in cbf_instances(50, 4, 2, gen(4)))
    fast, general = _grads(_fast_solve, H, F, A, b), _grads(_general, H, F, A, b)
    assert fast[0].dtype == torch.float32
    assert torch.equal(fast[0], general[0])  # float64 solve, rounded once
    _assert_same(fast, general, rtol=1e-6)


@pytest.mark.parametrize(
    "kind", ["duplicate", "parallel", "band", "equality", "zero", "at_optimum", "scaled"])
def test_degenerate_rows_match_or_are_declined(kind):
    H, F, A, b = degenerate_instances(kind, 200, gen(5))
    u = _fast.solve(H, F, A, b, "explicit", "relax")
    want = _general(H, F, A, b)
    if u is not None:
        torch.testing.assert_close(u, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(solve_qp(H, F, A, b, method="explicit"), want, rtol=1e-12,
                               atol=1e-12)


def test_declines_what_the_general_path_treats_otherwise():
    H, F, A, b = cbf_instances(4, 3, 2, gen(6))
    infeasible = infeasible_instances(4, gen(7))
    bad_H = H.clone()
    bad_H[1] = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=f64)  # indefinite
    ill_H = H.clone()
    ill_H[2] = torch.tensor([[1.0, 0.0], [0.0, 1e-11]], dtype=f64)
    zero_A = A.clone()
    zero_A[0, 1] = 0.0
    nan_F = F.clone()
    nan_F[3, 0] = float("nan")
    asym_H = H.clone()
    asym_H[0, 0, 1] += 1.0
    for args in [infeasible, (bad_H, F, A, b), (ill_H, F, A, b), (H, F, zero_A, b),
                 (H, nan_F, A, b), (asym_H, F, A, b), (H, F * 1e70, A, b),
                 (H, F, A * 1e-70, b)]:
        assert _fast.solve(*args, "explicit", "relax") is None
    assert _fast.solve(H, F, A, b, "general", "relax") is None
    assert _fast.solve(H, F, A, b, "bogus", "relax") is None
    assert _fast.solve(H, F, A, b, "explicit", "bogus") is None
    assert _fast.solve(H, F[:, :1], A, b, "explicit", "relax") is None  # shapes disagree
    m_big = cbf_instances(2, 40, 2, gen(8))
    assert _fast.solve(*m_big, "auto", "relax") is None  # auto picks "general" at m = 40
    # and solve_qp answers as the general path does: relaxed, raised, refused
    torch.testing.assert_close(solve_qp(*infeasible), _general(*infeasible))
    with pytest.raises(InfeasibleQPError):
        solve_qp(*infeasible, on_infeasible="raise")
    with pytest.raises(ValueError, match="positive definite"):
        solve_qp(bad_H, F, A, b)
    with pytest.raises(ValueError, match="finite"):
        solve_qp(H, nan_F, A, b)
    with pytest.raises(ValueError, match="symmetric"):
        solve_qp(asym_H, F, A, b)
    with pytest.raises(ValueError, match="method"):
        solve_qp(H, F, A, b, method="bogus")


def test_grad_mode_and_tensor_kinds():
    H, F, A, b = cbf_instances(3, 2, 2, gen(9))
    with torch.no_grad():
        u = solve_qp(H, F.clone().requires_grad_(), A, b)
    assert u.grad_fn is None and not u.requires_grad
    with torch.inference_mode():
        torch.testing.assert_close(solve_qp(H, F, A, b), _general(H, F, A, b))
    param = torch.nn.Parameter(F.clone())  # (a subclass: the general path)
    assert _fast.solve(H, param, A, b, "explicit", "relax") is None


@pytest.mark.parametrize("identity", [False, True])
def test_gradients_match_finite_differences(identity):
    H, F, A, b = cbf_instances(6, 3, 2, gen(10))
    H = None if identity else H
    weights = torch.cos(torch.arange(12, dtype=f64)).view(6, 2)

    def loss(H, F, A, b):
        return float((_fast_solve(H, F, A, b) * weights).sum())

    _, grads = _grads(_fast_solve, H, F, A, b)
    inputs = [t for t in (H, F, A, b) if t is not None]
    eps = 1e-6
    for k, (t, g) in enumerate(zip(inputs, grads, strict=True)):
        numeric = torch.zeros_like(t)
        for i in range(t.numel()):
            up, down = t.clone(), t.clone()
            up.view(-1)[i] += eps
            down.view(-1)[i] -= eps
            if t is H:  # perturb symmetrically (H stays symmetric): compare the sym. part
                up, down = 0.5 * (up + up.mT), 0.5 * (down + down.mT)
            args_up = [up if j == k else s for j, s in enumerate(inputs)]
            args_down = [down if j == k else s for j, s in enumerate(inputs)]
            if H is None:
                args_up, args_down = [None, *args_up], [None, *args_down]
            numeric.view(-1)[i] = (loss(*args_up) - loss(*args_down)) / (2 * eps)
        want = 0.5 * (g + g.mT) if t is H else g
        torch.testing.assert_close(numeric, want, rtol=1e-5, atol=1e-6)


def test_a_prepared_solver_equals_solve_and_declines_other_layouts():
    # as an ABNet at batch 1: A shared by the heads, F and b per head
    H, F0, A0, b0 = cbf_instances(4, 3, 2, gen(12))
    F, b, A = F0.view(4, 1, 2), b0.view(4, 1, 3), A0[:1]
    run = _fast.solver_for(None, F, A, b, "auto", "relax")
    solved = 0
    for seed in range(8):  # other values of the same layout
        _, F2, A2, b2 = cbf_instances(4, 3, 2, gen(20 + seed))
        F2, b2, A2 = F2.view(4, 1, 2), b2.view(4, 1, 3), A2[:1].clone()
        u, want = run(None, F2, A2, b2), _fast.solve(None, F2, A2, b2, "auto", "relax")
        assert (u is None and want is None) or torch.equal(u, want)
        solved += u is not None
    assert solved >= 4
    with_H = _fast.solver_for(H, F0, A0, b0, "explicit", "relax")
    assert torch.equal(with_H(H, F0, A0, b0), _fast_solve(H, F0, A0, b0))
    assert with_H(None, F0, A0, b0) is None  # (H = I instead of H)
    # another dtype, shape, layout or kind of tensor, a gradient wanted: declined
    assert run(None, F.float(), A.float(), b.float()) is None
    assert run(None, F[:2], A, b[:2]) is None
    assert run(None, F, A.expand(4, 3, 2), b) is None
    assert run(None, torch.nn.Parameter(F.clone()), A, b) is None
    assert run(None, F.clone().requires_grad_(), A, b) is None
    with torch.no_grad():
        assert torch.equal(run(None, F.clone().requires_grad_(), A, b), _fast_solve(None, F, A, b))
    # values the C code declines: None, as solve gives (solve_qp answers then)
    nan_F = F.clone()
    nan_F[1, 0, 0] = float("nan")
    assert _fast.solve(None, nan_F, A, b, "auto", "relax") is None
    assert run(None, nan_F, A, b) is None
    # what solve does not take is not prepared
    assert _fast.solver_for(None, F, A, b, "general", "relax") is None
    assert _fast.solver_for(*cbf_instances(2, 40, 2, gen(8)), "auto", "relax") is None
