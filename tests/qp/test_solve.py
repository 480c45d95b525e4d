import numpy as np
import pytest
import torch
from qp_problems import (
    cbf_instances,
    degenerate_instances,
    infeasible_instances,
    random_spd,
    reference_relaxed,
    reference_solve,
    strict_instances,
)

from abnet._errors import InfeasibleQPError
from abnet.qp import QPInfo, solve_qp

f64 = torch.float64
# max |u - u_ref| against quadprog, float64 (documented in solve_qp).
TOL = {"explicit": 1e-8, "general": 1e-6}
RELAX_TOL = 1e-5
DEGENERATE = ["duplicate", "parallel", "band", "equality", "zero", "at_optimum", "scaled"]


def gen(seed):
    return torch.Generator().manual_seed(seed)


def check_against_reference(H, F, A, b, method, simplify=True):
    pytest.importorskip("quadprog")
    u, info = solve_qp(H, F, A, b, method=method, return_info=True)
    ref = reference_solve(H, F, A, b, simplify)
    err = np.abs(u.numpy() - ref).max()
    assert err <= TOL[method], f"max |u - u_ref| = {err:.3g}"
    assert bool(info.feasible.all())
    slack = (A @ u[..., None])[..., 0] - b
    assert float(slack.max()) <= 1e-9 * (1 + float(b.abs().max()))
    return info


# ---------------------------------------------------------------- accuracy vs quadprog
# Instance counts: CBF 4 x 1500 + degenerate 7 x 2 x 300 + q = 3 1000 = 11200 for explicit.


@pytest.mark.parametrize("m", [1, 2, 4, 8])
def test_cbf_explicit_matches_quadprog(m):
    check_against_reference(*cbf_instances(1500, m, 2, gen(m)), "explicit", simplify=False)


@pytest.mark.parametrize("kind", DEGENERATE)
@pytest.mark.parametrize("q", [2, 3])
def test_degenerate_explicit_matches_quadprog(kind, q):
    check_against_reference(*degenerate_instances(kind, 300, gen(q), q=q), "explicit")


def test_q3_explicit_matches_quadprog():
    check_against_reference(*cbf_instances(1000, 6, 3, gen(7)), "explicit", simplify=False)


@pytest.mark.parametrize("m", [1, 4, 8])
def test_cbf_general_matches_quadprog(m):
    info = check_against_reference(*cbf_instances(500, m, 2, gen(10 + m)), "general", False)
    assert info.method == "general" and info.iterations is not None
    assert int(info.iterations.max()) <= 50


@pytest.mark.parametrize("kind", DEGENERATE)
def test_degenerate_general_matches_quadprog(kind):
    check_against_reference(*degenerate_instances(kind, 200, gen(3), q=3), "general")


def test_general_larger_problems():
    check_against_reference(*cbf_instances(200, 20, 5, gen(4)), "general", simplify=False)


def test_methods_agree_on_strict_instances():
    H, F, A, b, u_star, _ = strict_instances(500, 3, 5, 2, gen(5))
    for method in ("explicit", "general"):
        u = solve_qp(H, F, A, b, method=method)
        torch.testing.assert_close(u, u_star, atol=TOL[method], rtol=0)


@pytest.mark.parametrize("q,m_max", [(1, 64), (2, 32), (3, 12), (4, 7), (5, 7)])
def test_auto_method_choice(q, m_max):
    # the measured switch points (benchmarks/qp_switch.py)
    H, F, A, b = cbf_instances(4, m_max, q, gen(6))
    assert solve_qp(H, F, A, b, return_info=True)[1].method == "explicit"
    H, F, A, b = cbf_instances(4, m_max + 1, q, gen(6))
    assert solve_qp(H, F, A, b, return_info=True)[1].method == "general"


def test_auto_method_choice_beyond_measured_q():
    H, F, A, b = cbf_instances(4, 6, 6, gen(6))  # 64 candidates
    assert solve_qp(H, F, A, b, return_info=True)[1].method == "explicit"
    H, F, A, b = cbf_instances(4, 7, 6, gen(6))  # 128 candidates
    assert solve_qp(H, F, A, b, return_info=True)[1].method == "general"


# ---------------------------------------------------------------- infeasibility


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_infeasible_relaxed_matches_reference(method):
    pytest.importorskip("quadprog")
    H, F, A, b = infeasible_instances(300, gen(8))
    u, info = solve_qp(H, F, A, b, method=method, return_info=True)
    assert not bool(info.feasible.any())
    ref = reference_relaxed(H, F, A, b)
    assert np.abs(u.numpy() - ref).max() <= RELAX_TOL
    viol = (A @ u[..., None])[..., 0] - b
    torch.testing.assert_close(info.max_violation, viol.clamp(min=0).amax(-1))
    # rows 0 and 1 (a·u <= b0, -a·u <= b1, b0 + b1 < 0) cannot both hold: the larger of the
    # two violations is at least half the gap
    assert bool((info.max_violation >= -(b[:, 0] + b[:, 1]) / 2 - 1e-9).all())


def test_zero_row_with_negative_bound_is_infeasible():
    A = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=f64)
    b = torch.tensor([-0.5, 1.0], dtype=f64)
    u, info = solve_qp(None, torch.tensor([-3.0, 0.0], dtype=f64), A, b, return_info=True)
    assert not bool(info.feasible)
    torch.testing.assert_close(u, torch.tensor([1.0, 0.0], dtype=f64), atol=1e-6, rtol=0)
    torch.testing.assert_close(info.max_violation, torch.tensor(0.5, dtype=f64))


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_raise_lists_exactly_the_infeasible_indices(method):
    Hf, Ff, Af, bf = cbf_instances(12, 4, 2, gen(9))
    Hi, Fi, Ai, bi = infeasible_instances(12, gen(9))
    bad = torch.zeros(12, dtype=torch.bool)
    bad[[1, 5, 6, 11]] = True
    pick = lambda x, y: torch.where(bad.reshape(-1, *[1] * (x.dim() - 1)), y, x)  # noqa: E731
    pairs = zip((Hf, Ff, Af, bf), (Hi, Fi, Ai, bi), strict=True)
    H, F, A, b = (pick(x, y).reshape(3, 4, *x.shape[1:]) for x, y in pairs)
    with pytest.raises(InfeasibleQPError, match=r"4 infeasible QP\(s\) at batch indices \(0, 1\)"):
        solve_qp(H, F, A, b, method=method, on_infeasible="raise")
    try:
        solve_qp(H, F, A, b, method=method, on_infeasible="raise")
    except InfeasibleQPError as err:
        assert err.indices == ((0, 1), (1, 1), (1, 2), (2, 3))
        assert all(v > 0.01 for v in err.max_violation)
    _, info = solve_qp(H, F, A, b, method=method, return_info=True)
    assert torch.equal(~info.feasible, bad.reshape(3, 4))


# ---------------------------------------------------------------- gradients


def _kkt_gradients(H, F, A, b, u, lam, k, c):
    """d(c·u)/d(H, F, A, b) by implicit differentiation of the KKT system of active rows < k."""
    gH, gF, gA, gb = (torch.zeros_like(t) for t in (H, F, A, b))
    for i in range(H.shape[0]):
        q = H.shape[-1]
        As = A[i, :k].numpy()
        K = np.block([[H[i].numpy(), As.T], [As, np.zeros((k, k))]])
        aw = np.linalg.solve(K, np.concatenate([c[i].numpy(), np.zeros(k)]))
        a, w = aw[:q], aw[q:]
        ui, li = u[i].numpy(), lam[i, :k].numpy()
        gF[i] = torch.from_numpy(-a)
        gH[i] = torch.from_numpy(-0.5 * (np.outer(a, ui) + np.outer(ui, a)))
        gA[i, :k] = torch.from_numpy(-np.outer(li, a) - np.outer(w, ui))
        gb[i, :k] = torch.from_numpy(w)
    return gH, gF, gA, gb


@pytest.mark.parametrize("method", ["explicit", "general"])
@pytest.mark.parametrize("q,m,k", [(2, 4, 1), (2, 4, 2), (3, 5, 2)])
def test_gradients_match_implicit_kkt(method, q, m, k):
    H, F, A, b, u_star, lam = strict_instances(50, q, m, k, gen(20 + k))
    c = torch.randn(50, q, generator=gen(1), dtype=f64)
    leaves = [t.clone().requires_grad_() for t in (H, F, A, b)]
    u = solve_qp(*leaves, method=method)
    (u * c).sum().backward()
    expected = _kkt_gradients(H, F, A, b, u_star, lam, k, c)
    for leaf, exp in zip(leaves, expected, strict=True):
        torch.testing.assert_close(leaf.grad, exp, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_gradcheck(method):
    H, F, A, b, _, _ = strict_instances(2, 2, 3, 2 if method == "explicit" else 1, gen(30))
    leaves = [t.clone().requires_grad_() for t in (H, F, A, b)]
    assert torch.autograd.gradcheck(lambda *x: solve_qp(*x, method=method), leaves)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_gradcheck_identity_hessian_q3(method):
    g = gen(31)
    A = torch.randn(1, 4, 3, generator=g, dtype=f64)
    u = torch.randn(1, 3, generator=g, dtype=f64)
    b = (A @ u[..., None])[..., 0] + torch.tensor([0, 0, 0, 0.7], dtype=f64)
    lam = torch.tensor([0.6, 1.2, 0.9, 0], dtype=f64)
    F = -u - (A.mT @ lam[:, None])[..., 0]  # rows 0-2 active at u with λ > 0
    assert torch.allclose(solve_qp(None, F, A, b, method=method), u, atol=1e-9)
    leaves = [t.clone().requires_grad_() for t in (F, A, b)]
    assert torch.autograd.gradcheck(lambda *x: solve_qp(None, *x, method=method), leaves)


# ---------------------------------------------------------------- dtypes, modes, shapes


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_float32(method):
    pytest.importorskip("quadprog")
    H, F, A, b = cbf_instances(500, 4, 2, gen(40))
    ref = reference_solve(H, F, A, b)
    u, info = solve_qp(*(t.float() for t in (H, F, A, b)), method=method, return_info=True)
    assert u.dtype == torch.float32 and info.max_violation.dtype == torch.float32
    assert np.abs(u.double().numpy() - ref).max() <= 1e-3
    assert bool(info.feasible.all())


def test_no_grad_same_values():
    H, F, A, b = cbf_instances(100, 4, 2, gen(41))
    F.requires_grad_()
    u = solve_qp(H, F, A, b)
    with torch.no_grad():
        u_ng = solve_qp(H, F, A, b)
    assert u.requires_grad and not u_ng.requires_grad
    torch.testing.assert_close(u.detach(), u_ng, atol=0, rtol=0)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_broadcasting_heads(method):
    h, B, m, q = 3, 5, 4, 2
    _, F, A, b = cbf_instances(h * B, m, q, gen(42))
    F, b = F.reshape(h, B, q), b.reshape(h, B, m)
    A = A[:B].clone().requires_grad_()
    u = solve_qp(None, F, A, b, method=method)
    assert u.shape == (h, B, q)
    A_full = A.detach().expand(h, B, m, q)
    u_loop = torch.stack([solve_qp(None, F[i], A_full[i], b[i], method=method) for i in range(h)])
    torch.testing.assert_close(u.detach(), u_loop, atol=1e-12, rtol=0)
    u.sum().backward()
    assert A.grad.shape == (B, m, q)


def test_unbatched_and_empty_batch():
    u = solve_qp(None, torch.tensor([-2.0, -2.0]), torch.tensor([[1.0, 1.0]]), torch.tensor([1.0]))
    torch.testing.assert_close(u, torch.tensor([0.5, 0.5]))
    u = solve_qp(None, torch.zeros(0, 2), torch.zeros(0, 3, 2), torch.zeros(0, 3))
    assert u.shape == (0, 2)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_no_constraints(method):
    H = random_spd(6, 3, gen(43))
    F = torch.randn(6, 3, generator=gen(44), dtype=f64)
    A, b = H.new_zeros(6, 0, 3), H.new_zeros(6, 0)
    u, info = solve_qp(H, F, A, b, method=method, return_info=True)
    torch.testing.assert_close(u, -torch.linalg.solve(H, F), atol=1e-12, rtol=0)
    assert info.active.shape == (6, 0) and bool(info.feasible.all())
    assert float(info.max_violation.abs().max()) == 0.0


def test_info_record():
    H, F, A, b, u_star, lam = strict_instances(20, 2, 4, 1, gen(45))
    u, info = solve_qp(H, F, A, b, return_info=True)
    assert isinstance(info, QPInfo) and info.method == "explicit" and info.iterations is None
    expected_active = torch.zeros(20, 4, dtype=torch.bool)
    expected_active[:, 0] = True
    assert torch.equal(info.active, expected_active)
    assert float(info.max_violation.max()) <= 1e-12
    with pytest.raises(AttributeError):
        info.method = "general"  # frozen


def test_active_at_unconstrained_optimum_flags_row():
    A = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=f64)
    b = torch.tensor([1.0, 5.0], dtype=f64)
    u, info = solve_qp(None, torch.tensor([-1.0, 0.0], dtype=f64), A, b, return_info=True)
    torch.testing.assert_close(u, torch.tensor([1.0, 0.0], dtype=f64))
    assert info.active.tolist() == [True, False]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("method", ["explicit", "general"])
def test_cuda_matches_cpu(method):
    H, F, A, b = cbf_instances(256, 4, 2, gen(46))
    u_cpu = solve_qp(H, F, A, b, method=method)
    u_gpu, info = solve_qp(*(t.cuda() for t in (H, F, A, b)), method=method, return_info=True)
    assert u_gpu.is_cuda and info.feasible.is_cuda
    torch.testing.assert_close(u_gpu.cpu(), u_cpu, atol=1e-9, rtol=0)
