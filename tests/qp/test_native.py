"""The compiled q <= 2 path of the explicit method against its tensor code (abnet/qp/_native.py).

The tensor code is the reference: both must give the same controls, flags and gradients (to
rounding) on random, degenerate and infeasible problems, with H or without; the magnitudes of
the one-pass input check must equal torch's; and without a compiler everything still runs.
"""

import os
import warnings
from pathlib import Path

import pytest
import torch
from qp_problems import cbf_instances, degenerate_instances, infeasible_instances

from abnet.qp import _native, solve_qp
from abnet.qp._check import check_inputs
from abnet.qp._explicit import ExplicitQP

f64 = torch.float64

pytestmark = pytest.mark.skipif(_native.library() is None, reason="no C compiler")


def gen(seed):
    return torch.Generator().manual_seed(seed)


def _solve_both(H, F, A, b, monkeypatch):
    """u, info.feasible and the gradients of (H, F, A, b), compiled path then tensor code."""
    out = []
    for flag in ("1", "0"):
        monkeypatch.setenv("ABNET_NATIVE", flag)
        leaves = [None if t is None else t.clone().requires_grad_() for t in (H, F, A, b)]
        u, info = solve_qp(*leaves, method="explicit", return_info=True)
        weights = torch.sin(torch.arange(u.numel(), dtype=f64)).view_as(u)
        grads = torch.autograd.grad((u * weights).sum(), [t for t in leaves if t is not None])
        out.append((u.detach(), info, grads))
    return out


def _assert_same(native, tensor, gradients=True):
    (u_n, info_n, g_n), (u_t, info_t, g_t) = native, tensor
    assert torch.equal(info_n.feasible, info_t.feasible)
    assert torch.equal(info_n.active, info_t.active)
    # (feasible rows violate by round-off, which differs with u's last bits)
    torch.testing.assert_close(info_n.max_violation, info_t.max_violation, rtol=1e-9,
                               atol=1e-9)
    scale = 1 + u_t.abs()
    assert float(((u_n - u_t).abs() / scale).max()) <= 1e-12
    if not gradients:
        return
    for a, b in zip(g_n, g_t, strict=True):
        assert float((a - b).abs().max()) <= 1e-10 * (1 + float(b.abs().max()))


@pytest.mark.parametrize("q,m", [(1, 1), (1, 3), (2, 1), (2, 2), (2, 4), (2, 9)])
@pytest.mark.parametrize("identity", [False, True])
def test_native_matches_tensor_code_on_random_qps(q, m, identity, monkeypatch):
    H, F, A, b = cbf_instances(600, m, q, gen(10 * m + q))
    _assert_same(*_solve_both(None if identity else H, F, A, b, monkeypatch))


@pytest.mark.parametrize("kind", ["duplicate", "parallel", "band", "zero", "at_optimum",
                                  "scaled"])
def test_native_matches_tensor_code_on_degenerate_rows(kind, monkeypatch):
    # "at_optimum": a row through the unconstrained optimum is active with λ = 0, so sets with
    # and without it give the same u, and rounding picks one (torch's CPU kernels fuse
    # multiply-adds, the C code does not): the gradients are then different elements of the
    # generalised derivative, and only u and the flags can be compared.
    H, F, A, b = degenerate_instances(kind, 400, gen(3))
    _assert_same(*_solve_both(H, F, A, b, monkeypatch), gradients=kind != "at_optimum")


def test_native_matches_tensor_code_on_infeasible_qps(monkeypatch):
    H, F, A, b = infeasible_instances(300, gen(5))
    native, tensor = _solve_both(H, F, A, b, monkeypatch)
    assert not bool(tensor[1].feasible.any())
    _assert_same(native, tensor)


def test_native_matches_tensor_code_on_rescaled_and_broadcast_qps(monkeypatch):
    # entries beyond 1e60 are rescaled before the solve (info.max_violation in the caller's
    # units); A shared by a leading batch dimension is broadcast (as an ABNet's heads share it)
    H, F, A, b = cbf_instances(200, 3, 2, gen(12))
    big = 2.0 ** 220
    _assert_same(*_solve_both(H * big, F * big, A, b * 1e3, monkeypatch))
    heads = torch.rand(5, 1, 3, generator=gen(13), dtype=f64)
    _assert_same(*_solve_both(None, F[None].expand(5, -1, -1), A, b + heads, monkeypatch))
    # float32 inputs are solved in float64 and rounded: equal to float32 rounding
    (u_n, info_n, g_n), (u_t, info_t, g_t) = _solve_both(H.float(), F.float(), A.float(),
                                                         b.float(), monkeypatch)
    assert torch.equal(info_n.feasible, info_t.feasible)
    torch.testing.assert_close(u_n, u_t, rtol=1e-6, atol=1e-6)
    for a, c in zip(g_n, g_t, strict=True):
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-5)


def test_native_flags_the_same_first_pass_misses():
    # ExplicitQP itself (before solve_qp's fallbacks): same u, same found, on a batch mixing
    # feasible, infeasible and degenerate problems.
    parts = [cbf_instances(200, 4, 2, gen(1)), infeasible_instances(100, gen(2)),
             degenerate_instances("duplicate", 100, gen(4))]
    H, F, A, b = (torch.cat(ts) for ts in zip(*parts, strict=True))
    prob = check_inputs(H, F, A, b, "explicit", "relax")
    args = (prob.H, prob.F, prob.A, prob.b, prob.H_inv, False, prob.zero_rows)
    u_n, ok_n = ExplicitQP.apply(*args, True)
    u_t, ok_t = ExplicitQP.apply(*args, False)
    assert torch.equal(ok_n, ok_t) and 0 < int(ok_n.sum()) < len(ok_n)
    torch.testing.assert_close(u_n[ok_n], u_t[ok_n], atol=1e-12, rtol=1e-12)


def test_check_magnitudes_equal_torch():
    H, F, A, b = cbf_instances(50, 3, 2, gen(6))
    H = H.clone()
    H[:, 0, 1] += 1e-9  # slightly asymmetric
    A[7, 1] = 0.0
    mags, H_sym, H_inv = _native.check(H, F, A, b)
    rows = A.abs().amax(-1)
    H_s = 0.5 * (H + H.mT)
    det = H_s[:, 0, 0] * H_s[:, 1, 1] - H_s[:, 0, 1] ** 2
    want = [H.abs().max(), F.abs().max(), A.abs().max(), b.abs().max(), rows.min(),
            (H - H.mT).abs().max(), torch.minimum(H_s[:, 0, 0], det).min()]
    torch.testing.assert_close(torch.tensor(mags, dtype=f64), torch.stack(want), rtol=1e-15,
                               atol=0)
    torch.testing.assert_close(H_sym, H_s, rtol=0, atol=0)
    torch.testing.assert_close(H_inv, torch.linalg.inv(H_s), rtol=1e-13, atol=0)
    F_nan = F.clone()
    F_nan[3, 1] = torch.nan
    assert torch.isnan(torch.tensor(_native.check(H, F_nan, A, b)[0][1]))


def test_info_at_the_same_u_equals_the_tensor_code():
    from abnet.qp._solve import ACTIVE_TOL, _scaled_slack, _violation

    H, F, A, b = infeasible_instances(100, gen(14), m=5)
    b = b.clone()
    b[:, 2] = (A[:, 2] * torch.randn(100, 2, generator=gen(15), dtype=f64)).sum(-1)
    prob = check_inputs(H, F, A, b, "explicit", "relax")
    u = torch.randn(100, 2, generator=gen(16), dtype=f64)
    worst, active = _native.info(prob.H_inv, prob.F, prob.A, prob.b, None, u, 1e-7)
    torch.testing.assert_close(worst, _violation(prob, u).amax(-1), rtol=1e-14, atol=0)
    assert torch.equal(active, _scaled_slack(prob, u) >= -ACTIVE_TOL[torch.float64])
    assert 0 < int(active.sum()) < active.numel()


def test_native_gradcheck():
    H, F, A, b = cbf_instances(6, 3, 2, gen(8))
    for t in (H, F, A, b):
        t.requires_grad_()

    def fn(H, F, A, b):
        return solve_qp(0.5 * (H + H.mT), F, A, b, method="explicit")

    assert check_inputs(H, F, A, b, "explicit", "relax").native
    assert torch.autograd.gradcheck(fn, (H, F, A, b))


def test_without_a_compiler_one_warning_and_the_tensor_code_runs(monkeypatch, tmp_path):
    # (a missing compiler once turned the C path off without a word)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(RuntimeWarning, match=r"no C compiler \(CC='.*no-such-compiler'.* is not "
                                            r"found\); the tensor code runs instead \(same "
                                            r"results, slower\): set CC to a C compiler, or "
                                            r"ABNET_NATIVE=0 to silence this$") as rec:
        assert _native.library() is None
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process
        assert _native.library() is None
    H, F, A, b = cbf_instances(20, 2, 2, gen(9))
    assert not check_inputs(H, F, A, b, "explicit", "relax").native
    u = solve_qp(H, F, A, b)
    monkeypatch.delenv("CC")
    torch.testing.assert_close(u, solve_qp(H, F, A, b), atol=1e-12, rtol=0)


def test_a_failing_compiler_warns_once_and_the_tensor_code_runs(monkeypatch, tmp_path,
                                                                failing_compiler):
    monkeypatch.setenv("CC", str(failing_compiler("cc")))
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "cache"))
    with pytest.warns(RuntimeWarning, match="no such thing"):
        assert _native.library() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # cached: no second warning, no second build
        assert _native.library() is None
    H, F, A, b = cbf_instances(20, 2, 2, gen(10))
    assert not check_inputs(H, F, A, b, "explicit", "relax").native
    assert not list((tmp_path / "cache").iterdir())  # no half-built file left behind


def test_compiled_once_into_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path))
    compiler = os.environ.get("CC", "cc")
    _native._load.cache_clear()
    try:
        assert _native.library() is not None
        built = sorted(Path(tmp_path).iterdir())  # the library and its size and hash
        assert [p.suffix for p in built] == [".json", ".so"]
        stamp = built[1].stat().st_mtime_ns
        _native._load.cache_clear()
        assert _native._load(compiler) is not None
        assert sorted(Path(tmp_path).iterdir()) == built  # loaded, not rebuilt
        assert built[1].stat().st_mtime_ns == stamp
    finally:
        _native._load.cache_clear()
