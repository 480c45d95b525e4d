"""SafetyFilter against a hand-derived unicycle HOCBF-QP solved by quadprog, and its contract."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from abnet import InfeasibleQPError
from abnet.cbf import HOCBF, FilterInfo, SafetyConstraint, SafetyFilter

from . import problems as P

DT = torch.float64
X0, Y0, R = P.ROBOT["x0"], P.ROBOT["y0"], P.ROBOT["R"]
U_MAX = 1.0


def _hocbf(bounds: bool = True) -> HOCBF:
    con = SafetyConstraint(P.ROBOT2D.b, relative_degree=2, name="obstacle")
    lim = {"u_min": -U_MAX, "u_max": U_MAX} if bounds else {}
    return HOCBF(P.ROBOT2D.system, con, **lim)


def _rows_by_hand(x: np.ndarray, p1: float, p2: float) -> tuple[np.ndarray, float]:
    """The unicycle's HOCBF row a·u >= c written out (b of relative degree 2, linear α)."""
    px, py, th, v = x
    dx, dy = px - X0, py - Y0
    b = dx * dx + dy * dy - R * R
    bdot = 2 * dx * v * math.cos(th) + 2 * dy * v * math.sin(th)
    psi1 = bdot + p1 * b
    lf = 2 * v * v + p1 * bdot
    lg = np.array([
        -2 * dx * v * math.sin(th) + 2 * dy * v * math.cos(th),  # d psi1 / d theta
        2 * dx * math.cos(th) + 2 * dy * math.sin(th),  # d psi1 / d v
    ])
    return lg, -(lf + p2 * psi1)


def _reference(x: np.ndarray, u_nom: np.ndarray, p1: float, p2: float, W: np.ndarray,
               bounds: bool) -> np.ndarray:
    quadprog = pytest.importorskip("quadprog")
    lg, c = _rows_by_hand(x, p1, p2)
    C, d = [lg], [c]  # quadprog: C^T u >= d
    if bounds:
        for k in range(2):
            e = np.zeros(2)
            e[k] = 1.0
            C += [-e, e]
            d += [-U_MAX, -U_MAX]
    return quadprog.solve_qp(W, W @ u_nom, np.array(C).T, np.array(d), 0)[0]


def _states(count: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = P.ROBOT2D.sample(count, gen)
    return x[P.ROBOT2D.b(x) > 1.0]  # outside the obstacle


@pytest.mark.parametrize("bounds", [False, True])
@pytest.mark.parametrize("penalties", [1.0, (0.5, 2.0)])
@pytest.mark.parametrize("weights", [None, (1.0, 4.0)])
def test_equals_quadprog_on_hand_derived_rows(bounds, penalties, weights):
    x = _states(64)
    gen = torch.Generator().manual_seed(1)
    u_nom = 3 * torch.randn(x.shape[0], 2, generator=gen, dtype=DT)
    filt = SafetyFilter(_hocbf(bounds), penalties, H=weights)
    u, info = filt(x, u_nom)
    p1, p2 = (penalties, penalties) if isinstance(penalties, float) else penalties
    W = np.diag(weights) if weights is not None else np.eye(2)
    checked = 0
    for k in range(x.shape[0]):
        if not bool(info.feasible[k]):
            continue
        ref = _reference(x[k].numpy(), u_nom[k].numpy(), p1, p2, W, bounds)
        np.testing.assert_allclose(u[k].numpy(), ref, atol=1e-7, rtol=1e-7)
        checked += 1
    assert checked >= x.shape[0] // 2
    if not bounds:  # one row, never infeasible where L_g psi != 0
        assert bool(info.feasible.all())
    # the margin is the hand-derived one at the applied control
    for k in range(x.shape[0]):
        lg, c = _rows_by_hand(x[k].numpy(), p1, p2)
        assert float(info.margin[k, 0]) == pytest.approx(lg @ u[k].numpy() - c, abs=1e-6)


def test_intervenes_only_where_the_nominal_control_is_unsafe():
    x = _states(200)
    u_nom = torch.zeros(x.shape[0], 2, dtype=DT)
    filt = SafetyFilter(_hocbf(False))
    u, info = filt(x, u_nom)
    lg, c = zip(*(_rows_by_hand(xk.numpy(), 1.0, 1.0) for xk in x), strict=True)
    unsafe = torch.tensor([ci > 0 for ci in c])  # 0 violates lg·0 >= c
    assert bool(unsafe.any()) and bool((~unsafe).any())
    assert torch.equal(info.intervened, unsafe)
    assert torch.equal(u[~unsafe], u_nom[~unsafe])
    assert bool((info.margin >= -1e-9).all())
    assert bool(info.certificate.holds[info.feasible & (info.certificate.psi[:, 0, 1] >= 0)].all())


def test_leading_dims_broadcast_and_match_the_flat_call():
    x = _states(40)[:12].reshape(3, 4, 4)
    u_nom = torch.tensor([0.3, -0.7], dtype=DT)
    filt = SafetyFilter(_hocbf())
    u, info = filt(x, u_nom)
    flat, finfo = filt(x.reshape(12, 4), u_nom.expand(12, 2))
    assert u.shape == (3, 4, 2) and info.margin.shape == (3, 4, 1)
    assert info.feasible.shape == (3, 4) and info.certificate.holds.shape == (3, 4)
    torch.testing.assert_close(u.reshape(12, 2), flat, rtol=0, atol=0)
    torch.testing.assert_close(info.psi.reshape(12, 1), finfo.psi, rtol=0, atol=0)


def test_one_state_without_batch_dims():
    filt = SafetyFilter(_hocbf())
    u, info = filt(torch.tensor([20.0, 25.0, 0.0, 3.0], dtype=DT), torch.tensor([0.0, 1.0]))
    assert u.shape == (2,) and info.feasible.shape == () and info.margin.shape == (1,)
    assert u.dtype == DT  # promoted: float64 state, float32 control


def test_array_likes_are_read_as_float64():
    filt = SafetyFilter(_hocbf())
    u, info = filt([20.0, 25.0, 0.0, 3.0], np.array([0.0, 1.0]))
    assert isinstance(u, torch.Tensor) and u.dtype == DT and u.shape == (2,)


def test_float32_follows_the_inputs():
    x = _states(8).float()
    u, info = SafetyFilter(_hocbf())(x, torch.zeros(x.shape[0], 2))
    ref, _ = SafetyFilter(_hocbf())(x.double(), torch.zeros(x.shape[0], 2, dtype=DT))
    assert u.dtype == torch.float32
    torch.testing.assert_close(u.double(), ref, atol=1e-3, rtol=1e-4)


def test_gradients_match_finite_differences():
    x = torch.tensor([[22.0, 27.0, 0.3, 2.0], [24.0, 20.0, -0.2, 1.5]], dtype=DT)
    u_nom = torch.tensor([[0.1, 0.9], [-0.3, 0.8]], dtype=DT)
    filt = SafetyFilter(_hocbf(False))
    _, info = filt(x, u_nom)
    assert info.intervened.tolist() == [True, False]  # one active row, one identity gradient

    def fn(xx, uu):
        return filt(xx, uu)[0]

    assert torch.autograd.gradcheck(fn, (x.clone().requires_grad_(),
                                         u_nom.clone().requires_grad_()))


def test_non_finite_rows_get_the_fallback_and_the_rest_is_untouched():
    x = _states(40)[:4].clone()
    u_nom = torch.full((4, 2), 0.5, dtype=DT)
    x[1, 0] = math.nan
    u_nom[2, 1] = math.inf
    filt = SafetyFilter(_hocbf())
    u, info = filt(x, u_nom)
    ref, _ = filt(x[[0, 3]], u_nom[[0, 3]])
    assert bool(u.isfinite().all())
    torch.testing.assert_close(u[[0, 3]], ref, rtol=0, atol=0)
    assert torch.equal(u[1:3], torch.zeros(2, 2, dtype=DT))
    assert info.feasible.tolist() == [True, False, False, True]
    assert info.fallback.tolist() == [False, True, True, False]
    assert info.intervened[1] and info.intervened[2]
    assert not bool(info.certificate.holds[1])
    assert info.certificate.explain(1).startswith("fails (b)")
    assert bool(info.margin[1].isnan().all())


def test_rows_that_are_not_finite_at_a_finite_state_get_the_fallback():
    def b(x):
        return torch.log(x[..., 0])  # -inf / NaN for px <= 0

    con = SafetyConstraint(b, relative_degree=2, name="log")
    probe = torch.rand(32, 4, generator=torch.Generator().manual_seed(0), dtype=DT) + 1
    filt = SafetyFilter(HOCBF(P.ROBOT2D.system, con, probe=probe))
    x = torch.tensor([[2.0, 0.0, 0.0, 1.0], [-1.0, 0.0, 0.0, 1.0]], dtype=DT)
    u, info = filt(x, torch.ones(2, 2, dtype=DT))
    assert bool(u.isfinite().all()) and info.fallback.tolist() == [False, True]
    assert torch.equal(u[1], torch.zeros(2, dtype=DT))


def _infeasible_case() -> tuple[SafetyFilter, torch.Tensor, torch.Tensor]:
    # fast, straight at the obstacle, the acceleration bounded: no admissible control
    x = torch.tensor([[X0 - R - 0.5, Y0, 0.0, 8.0], [5.0, 5.0, 0.0, 1.0]], dtype=DT)
    return _hocbf(), x, torch.tensor([[0.0, 1.0], [0.2, 0.2]], dtype=DT)


def test_relax_applies_the_least_violation_control_and_says_so():
    hocbf, x, u_nom = _infeasible_case()
    u, info = SafetyFilter(hocbf, on_infeasible="relax")(x, u_nom)
    assert info.feasible.tolist() == [False, True]
    assert info.relaxed.tolist() == [True, False]
    assert not bool(info.fallback.any())
    # the HOCBF row is relaxed, the bounds are not: it brakes as hard as the bound allows
    assert u[0].tolist() == pytest.approx([0.0, -U_MAX], abs=1e-9)
    assert info.certificate.qp_feasible.tolist() == [False, True]
    assert info.certificate.holds.tolist() == [False, True]
    assert float(info.margin[0, 0]) < 0


def test_fallback_on_infeasible_uses_the_fallback_control():
    hocbf, x, u_nom = _infeasible_case()
    u, info = SafetyFilter(hocbf, on_infeasible="fallback", fallback="zero")(x, u_nom)
    assert info.fallback.tolist() == [True, False] and not bool(info.relaxed.any())
    assert torch.equal(u[0], torch.zeros(2, dtype=DT))


def test_raise_names_the_infeasible_samples():
    hocbf, x, u_nom = _infeasible_case()
    filt = SafetyFilter(hocbf, on_infeasible="raise")
    with pytest.raises(InfeasibleQPError, match=r"1 infeasible QP\(s\) at batch indices \(0,\)"):
        filt(x, u_nom)
    with pytest.raises(InfeasibleQPError, match=r"at batch indices \(1, 0\)"):
        filt(torch.stack([x[1:], x[:1]]), u_nom[:1])
    filt(x[1:], u_nom[1:])  # a feasible batch passes


def test_hold_repeats_the_previous_control_until_reset():
    x = _states(40)[:3].clone()
    u_nom = torch.tensor([[0.5, -0.5]], dtype=DT).expand(3, 2)
    filt = SafetyFilter(_hocbf(), fallback="hold")
    u1, _ = filt(x, u_nom)
    bad = x.clone()
    bad[1, 2] = math.nan
    u2, info = filt(bad, u_nom)
    assert info.fallback.tolist() == [False, True, False]
    torch.testing.assert_close(u2[1], u1[1], rtol=0, atol=0)
    filt.reset()
    u3, _ = filt(bad, u_nom)
    assert torch.equal(u3[1], torch.zeros(2, dtype=DT))


def test_callable_fallback_sees_the_failing_samples_and_is_clipped():
    seen = []

    def brake(x, u_nom):
        seen.append((x.shape, u_nom.shape))
        return torch.tensor([[0.0, -5.0]], dtype=x.dtype).expand(x.shape[0], 2)

    x = _states(40)[:3].clone()
    x[2, 1] = math.inf
    u, info = SafetyFilter(_hocbf(), fallback=brake)(x, torch.zeros(3, 2, dtype=DT))
    assert seen == [(torch.Size([1, 4]), torch.Size([1, 2]))]
    assert u[2].tolist() == [0.0, -U_MAX]  # clipped to the bound


def test_callable_fallback_of_the_wrong_shape_is_refused():
    x = _states(40)[:2].clone()
    x[0, 0] = math.nan
    filt = SafetyFilter(_hocbf(), fallback=lambda x, u: torch.zeros(5))
    with pytest.raises(ValueError, match=r"fallback must return a \(1, 2\) control for the 1 "):
        filt(x, torch.zeros(2, 2, dtype=DT))


def test_from_env_builds_the_envs_hocbf_with_its_bounds():
    from abnet.envs import Robot2D

    env = Robot2D()
    filt = SafetyFilter.from_env(env, penalties=(1.0, 2.0))
    lo, hi = filt.hocbf.control_limits()
    elo, ehi = env.control_bounds
    assert lo.tolist() == elo.tolist() and hi.tolist() == ehi.tolist()
    assert filt.penalties.tolist() == [[1.0, 2.0]]
    unbounded = SafetyFilter.from_env(env, use_bounds=False).hocbf.control_limits()
    assert bool(unbounded[0].isinf().all())


def test_info_is_detached_and_typed():
    x = _states(40)[:2].clone().requires_grad_()
    u, info = SafetyFilter(_hocbf())(x, torch.zeros(2, 2, dtype=DT))
    assert isinstance(info, FilterInfo) and u.requires_grad
    for t in (info.margin, info.psi, info.certificate.margin):
        assert not t.requires_grad
    for t in (info.intervened, info.feasible, info.relaxed, info.fallback):
        assert t.dtype == torch.bool


def test_margin_keeps_the_condition_with_room_to_spare():
    x = _states(200)
    u_nom = torch.zeros(x.shape[0], 2, dtype=DT)
    plain, info0 = SafetyFilter(_hocbf(False))(x, u_nom)
    u, info = SafetyFilter(_hocbf(False), margin=100.0)(x, u_nom)
    assert bool(info.feasible.all())
    assert bool((info.margin >= 100.0 - 1e-6).all())  # the margin of the applied control
    # it intervenes wherever plain zero control meets the condition by less than 100
    lg, c = zip(*(_rows_by_hand(xk.numpy(), 1.0, 1.0) for xk in x), strict=True)
    tight = torch.tensor([ci > -100.0 for ci in c])
    assert torch.equal(info.intervened, tight)
    assert int(info.intervened.sum()) > int(info0.intervened.sum())


def test_margin_per_constraint_shifts_each_row():
    env_b = [SafetyConstraint(P.ROBOT2D.b, relative_degree=2, name="a"),
             SafetyConstraint(P.ROBOT2D.b, relative_degree=2, name="b")]
    hocbf = HOCBF(P.ROBOT2D.system, env_b)
    x = _states(50)
    _, info = SafetyFilter(hocbf, margin=(0.0, 3.0))(x, torch.zeros(x.shape[0], 2, dtype=DT))
    assert bool((info.margin[:, 1] >= 3.0 - 1e-6).all())
    torch.testing.assert_close(info.margin[:, 0], info.margin[:, 1])  # the same b: row 1 binds


def test_relaxed_control_is_the_least_violation_optimum_with_two_obstacles():
    from abnet.envs import Robot2D

    # at the first obstacle's centre its row is 0 u: no control reduces its violation, so
    # the optimum is the nominal control clipped to the bounds
    filt = SafetyFilter.from_env(Robot2D(obstacles=((40.0, 15.0, 6.0), (52.0, 8.0, 3.0))))
    x = torch.tensor([[40.0, 15.0, -2.49836182523404, 0.6144716440333091]], dtype=DT)
    u_nom = torch.tensor([[0.9577792370908886, 6.277743604455418]], dtype=DT)
    u, info = filt(x, u_nom)
    assert info.relaxed.tolist() == [True]
    assert u[0].tolist() == pytest.approx([0.9577792370908886, 5.0], abs=1e-9)


@pytest.mark.parametrize("size", [1e100, 1e150, 1e155, 1e200])
def test_a_huge_nominal_control_never_breaks_a_bound(size):
    from abnet.envs import Robot2D

    # float64 cannot tell the controls of the box apart from 1e100 away, and solve_qp's
    # verdict is relative to that distance: it called (2, 13.1) feasible with u2 <= 5
    env = Robot2D()
    filt = SafetyFilter.from_env(env)
    u, info = filt(env.initial_state(1), torch.tensor([[size, size]], dtype=DT))
    lo, hi = env.control_bounds
    assert bool(((u >= lo) & (u <= hi)).all()), u
    assert bool((info.margin >= 0).all())
