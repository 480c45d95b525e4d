"""HOCBF terms and rows vs hand-derived Lie derivatives (float64, 1e-10)."""

from __future__ import annotations

import math

import pytest
import torch

from abnet.cbf import CUBIC, HOCBF, ClassK, HOCBFTerms, SafetyConstraint, detect_relative_degree

from . import problems as P

TOL = {"atol": 1e-10, "rtol": 1e-10}
B = 16


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pen(shape: tuple[int, ...], seed: int = 1) -> torch.Tensor:
    return 0.2 + 2.0 * torch.rand(*shape, generator=_gen(seed), dtype=torch.float64)


def _close(actual: torch.Tensor, expected: torch.Tensor) -> None:
    torch.testing.assert_close(actual, expected, **TOL)


# ------------------------------------------------------------------ hand-derived references
# Each returns (psi_{m-1}, L_f psi_{m-1}, L_g psi_{m-1} (B, q)); a1 = (alpha_1, alpha_1').


def _linear():
    return (lambda s: s), (lambda s: torch.ones_like(s)), (lambda s: torch.zeros_like(s))


def _cubic():
    return (lambda s: s**3), (lambda s: 3 * s**2), (lambda s: 6 * s)


def robot_ref(x, p1, a1):
    px, py, th, v = x.unbind(-1)
    ex, ey = px - P.ROBOT["x0"], py - P.ROBOT["y0"]
    b = ex**2 + ey**2 - P.ROBOT["R"] ** 2
    lfb = 2 * ex * v * torch.cos(th) + 2 * ey * v * torch.sin(th)
    psi1 = lfb + p1 * a1[0](b)
    lf = 2 * v**2 + p1 * a1[1](b) * lfb
    lg = torch.stack(
        [
            -2 * ex * v * torch.sin(th) + 2 * ey * v * torch.cos(th),
            2 * ex * torch.cos(th) + 2 * ey * torch.sin(th),
        ],
        -1,
    )
    return psi1, lf, lg


def manip_ref(x, p1, a1):
    t1, w1, t2, w2 = x.unbind(-1)
    l1, l2 = P.MANIP["l1"], P.MANIP["l2"]
    ex = l1 * torch.cos(t1) + l2 * torch.cos(t2) - P.MANIP["x0"]
    ey = l1 * torch.sin(t1) + l2 * torch.sin(t2) - P.MANIP["y0"]
    b = ex**2 + ey**2 - P.MANIP["R"] ** 2
    vx = -l1 * torch.sin(t1) * w1 - l2 * torch.sin(t2) * w2
    vy = l1 * torch.cos(t1) * w1 + l2 * torch.cos(t2) * w2
    ax = -l1 * torch.cos(t1) * w1**2 - l2 * torch.cos(t2) * w2**2  # drift part (u = 0)
    ay = -l1 * torch.sin(t1) * w1**2 - l2 * torch.sin(t2) * w2**2
    lfb = 2 * ex * vx + 2 * ey * vy
    psi1 = lfb + p1 * a1[0](b)
    lf = 2 * vx**2 + 2 * vy**2 + 2 * ex * ax + 2 * ey * ay + p1 * a1[1](b) * lfb
    lg = torch.stack(
        [
            2 * ex * (-l1 * torch.sin(t1)) + 2 * ey * (l1 * torch.cos(t1)),
            2 * ex * (-l2 * torch.sin(t2)) + 2 * ey * (l2 * torch.cos(t2)),
        ],
        -1,
    )
    return psi1, lf, lg


def drive_ref(x, p1, a1):
    s, d, mu, v, delta = x.unbind(-1)
    lr, lfr, kap = P.DRIVE["lr"], P.DRIVE["lf"], P.DRIVE["kappa"]
    k = lr / (lr + lfr)
    beta = torch.atan(k * torch.tan(delta))
    dbeta = k / torch.cos(delta) ** 2 / (1 + (k * torch.tan(delta)) ** 2)
    c, sn, w = torch.cos(mu + beta), torch.sin(mu + beta), 1 - d * kap
    S, D = v * c / w, v * sn
    M = v / lr * torch.sin(beta) - kap * S
    es, ed = s - P.DRIVE["s0"], d - P.DRIVE["d0"]
    b = es**2 + ed**2 - P.DRIVE["R"] ** 2
    lfb = 2 * es * S + 2 * ed * D
    # L_f S = dS/dd * D + dS/dmu * M; L_f D = dD/dmu * M (v, delta have no drift)
    lfS = v * c * kap / w**2 * D - v * sn / w * M
    lfD = v * c * M
    psi1 = lfb + p1 * a1[0](b)
    lf = 2 * S**2 + 2 * D**2 + 2 * es * lfS + 2 * ed * lfD + p1 * a1[1](b) * lfb
    lg = torch.stack(
        [
            2 * es * c / w + 2 * ed * sn,  # d/dv (u1: acceleration)
            2 * es * (-v * sn * dbeta / w) + 2 * ed * (v * c * dbeta),  # d/ddelta (u2)
        ],
        -1,
    )
    return psi1, lf, lg


def single_ref(x):
    ex, ey = x[..., 0] - P.DISK["cx"], x[..., 1] - P.DISK["cy"]
    b = P.DISK["r"] ** 2 - ex**2 - ey**2
    return b, torch.zeros_like(b), torch.stack([-2 * ex, -2 * ey], -1)


def triple_ref(x, p1, p2, a1, a2):
    p, v, a = x.unbind(-1)
    b = 1 - p**2
    bd = -2 * p * v
    psi1 = bd + p1 * a1[0](b)
    lf_psi1 = -2 * v**2 - 2 * p * a + p1 * a1[1](b) * bd
    psi2 = lf_psi1 + p2 * a2[0](psi1)
    lf_lf_psi1 = -6 * v * a + p1 * (a1[2](b) * bd**2 + a1[1](b) * (-2 * v**2 - 2 * p * a))
    lf = lf_lf_psi1 + p2 * a2[1](psi1) * lf_psi1
    lg = (-2 * p).unsqueeze(-1)
    return psi2, lf, lg


# ------------------------------------------------------------------------ paper systems
PAPER = {
    "robot2d": (P.ROBOT2D, robot_ref),
    "manipulator": (P.MANIPULATOR, manip_ref),
    "driving": (P.DRIVING, drive_ref),
}


MODES = ["reverse", "forward"]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", sorted(PAPER))
@pytest.mark.parametrize("kind", ["linear", "cubic"])
def test_paper_systems_match_hand_derived(name, kind, mode):
    prob, ref = PAPER[name]
    con = SafetyConstraint(prob.b, name=name)
    hocbf = HOCBF(prob.system, [con], class_k=kind, autodiff=mode)
    assert hocbf.relative_degrees == (2,)
    assert hocbf.num_lower == 1
    x = prob.sample(B, _gen())
    p1, p2 = _pen((B, 1, 1), 1), _pen((B, 1), 2)
    terms = hocbf.terms(x, p1)
    a = _linear() if kind == "linear" else _cubic()
    psi, lf, lg = ref(x, p1[:, 0, 0], a)
    _close(terms.psi[:, 0], psi)
    _close(terms.lf[:, 0], lf)
    _close(terms.lg[:, 0], lg)
    _close(terms.alpha[:, 0], a[0](psi))
    _close(terms.psi_all[:, 0], torch.stack([prob.b(x), psi], -1))  # ψ_0 = b, ψ_1
    A, b = hocbf.rows(terms, p2)
    _close(A[:, 0], -lg)
    _close(b[:, 0], lf + p2[:, 0] * a[0](psi))
    u = torch.randn(B, 2, generator=_gen(3), dtype=torch.float64)
    _close(terms.margin(u, p2)[:, 0], lf + (lg * u).sum(-1) + p2[:, 0] * a[0](psi))
    # A u <= b is the same statement as margin >= 0
    _close(b[:, 0] - (A[:, 0] * u).sum(-1), terms.margin(u, p2)[:, 0])


@pytest.mark.parametrize("name", sorted(PAPER))
def test_relative_degree_detected_for_paper_systems(name):
    prob, _ = PAPER[name]
    assert detect_relative_degree(prob.system, prob.b) == 2
    assert detect_relative_degree(prob.system, prob.b, probe=prob.sample(4, _gen())) == 2


def test_relative_degree_one_single_integrator():
    prob = P.SINGLE_INTEGRATOR
    hocbf = HOCBF(prob.system, [SafetyConstraint(prob.b)], class_k="cubic")
    assert hocbf.relative_degrees == (1,) and hocbf.num_lower == 0
    x = prob.sample(B, _gen())
    terms = hocbf.terms(x, None)
    psi, lf, lg = single_ref(x)
    _close(terms.psi[:, 0], psi)
    _close(terms.lf[:, 0], lf)
    _close(terms.lg[:, 0], lg)
    top = _pen((B,), 4)  # shared form (...)
    A, b = hocbf.rows(terms, top)
    _close(b[:, 0], top * psi**3)
    # an empty lower tensor is accepted too
    _close(hocbf.terms(x, torch.zeros(B, 0, dtype=torch.float64)).lg, terms.lg)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("kinds", [("linear",) * 3, ("cubic", "linear", "cubic")])
def test_relative_degree_three_triple_integrator(kinds, mode):
    prob = P.TRIPLE_INTEGRATOR
    con = SafetyConstraint(prob.b, name="box")
    hocbf = HOCBF(prob.system, [con], class_k=list(kinds), autodiff=mode)
    assert hocbf.relative_degrees == (3,) and hocbf.num_lower == 2
    refs = {"linear": _linear(), "cubic": _cubic()}
    x = prob.sample(B, _gen())
    low = _pen((B, 2), 5)  # shared form (..., M_low)
    top = _pen((B, 1), 6)
    terms = hocbf.terms(x, low)
    psi, lf, lg = triple_ref(x, low[:, 0], low[:, 1], refs[kinds[0]], refs[kinds[1]])
    _close(terms.psi[:, 0], psi)
    _close(terms.lf[:, 0], lf)
    _close(terms.lg[:, 0], lg)
    _close(terms.alpha[:, 0], refs[kinds[2]][0](psi))
    b0 = prob.b(x)
    psi1 = -2 * x[:, 0] * x[:, 1] + low[:, 0] * refs[kinds[0]][0](b0)
    _close(terms.psi_all[:, 0], torch.stack([b0, psi1, psi], -1))
    A, b = hocbf(x, torch.cat([low, top], -1))
    _close(b[:, 0], lf + top[:, 0] * refs[kinds[2]][0](psi))


def test_custom_class_k_object_and_callable():
    prob = P.ROBOT2D
    x = prob.sample(B, _gen())
    p1 = _pen((B, 1), 7)
    quintic = ClassK(lambda s: s**5, name="quintic")
    a = (lambda s: s**5, lambda s: 5 * s**4)
    for spec in (quintic, lambda s: s**5):
        terms = HOCBF(prob.system, SafetyConstraint(prob.b), class_k=spec).terms(x, p1)
        psi, lf, lg = robot_ref(x, p1[:, 0], a)
        _close(terms.lf[:, 0], lf)
        _close(terms.alpha[:, 0], psi**5)
    assert CUBIC(torch.tensor(2.0)).item() == 8.0


# ------------------------------------------------------------- several constraints, bounds
def _speed(x):
    return 4.0 - x[..., 3]  # v <= 4: relative degree 1 (u2 is the acceleration)


def _obstacle2(x):
    return (x[..., 0] - 10.0) ** 2 + (x[..., 1] - 5.0) ** 2 - 4.0


@pytest.mark.parametrize("mode", MODES)
def test_multiple_constraints_with_different_degrees(mode):
    prob = P.ROBOT2D
    cons = [
        SafetyConstraint(prob.b, name="obs"),
        SafetyConstraint(_speed, name="speed"),
        SafetyConstraint(_obstacle2, relative_degree=2, name="obs2"),
    ]
    hocbf = HOCBF(prob.system, cons, u_min=[-1.0, -2.0], u_max=1.5, autodiff=mode)
    assert hocbf.relative_degrees == (2, 1, 2)
    assert hocbf.num_lower == 1 and hocbf.num_rows == 3 + 4
    x = prob.sample(B, _gen())
    low = _pen((B, 3, 1), 8)
    top = _pen((B, 3), 9)
    terms = hocbf.terms(x, low)
    psi0, lf0, lg0 = robot_ref(x, low[:, 0, 0], _linear())
    # second obstacle: the same formula with another centre
    saved = dict(P.ROBOT)
    try:
        P.ROBOT.update(x0=10.0, y0=5.0, R=2.0)
        psi2, lf2, lg2 = robot_ref(x, low[:, 2, 0], _linear())
    finally:
        P.ROBOT.update(saved)
    psi1 = 4.0 - x[:, 3]
    lg1 = torch.tensor([0.0, -1.0], dtype=torch.float64).expand(B, 2)
    _close(terms.psi, torch.stack([psi0, psi1, psi2], -1))
    _close(terms.lf, torch.stack([lf0, torch.zeros_like(lf0), lf2], -1))
    _close(terms.lg, torch.stack([lg0, lg1, lg2], -2))
    # ψ_0 = b and ψ_1 per constraint; the degree-1 speed limit has no ψ_1 (NaN)
    nan = torch.full_like(psi1, float("nan"))
    b_all = torch.stack([prob.b(x), psi1, _obstacle2(x)], -1)
    torch.testing.assert_close(terms.psi_all, torch.stack(
        [b_all, torch.stack([psi0, nan, psi2], -1)], -1), equal_nan=True, **TOL)
    A, b = hocbf.rows(terms, top)
    assert A.shape == (B, 7, 2) and b.shape == (B, 7)
    _close(A[:, :3], -terms.lg)
    _close(b[:, :3], terms.lf + top * terms.psi)
    eye = torch.eye(2, dtype=torch.float64)
    _close(A[:, 3:], torch.cat([eye, -eye]).expand(B, 4, 2))
    _close(b[:, 3:], torch.tensor([1.5, 1.5, 1.0, 2.0], dtype=torch.float64).expand(B, 4))
    # the convenience call: penalties (B, J, M); constraint 1 (degree 1) takes entry 0 as top
    pen = torch.cat([low, top.unsqueeze(-1)], -1)
    pen[:, 1, 0] = top[:, 1]
    A2, b2 = hocbf(x, pen)
    _close(A2, A)
    _close(b2, b)


def test_infinite_bounds_are_dropped_and_only_one_side():
    prob = P.ROBOT2D
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), u_max=torch.tensor([math.inf, 3.0]))
    assert hocbf.num_rows == 2
    x = prob.sample(4, _gen())
    A, b = hocbf.rows(hocbf.terms(x, _pen((4, 1))), _pen((4,)))
    _close(A[:, 1], torch.tensor([0.0, 1.0], dtype=torch.float64).expand(4, 2))
    _close(b[:, 1], torch.full((4,), 3.0, dtype=torch.float64))
    none = HOCBF(prob.system, SafetyConstraint(prob.b))
    assert none.rows(none.terms(x, _pen((4, 1))), _pen((4,)))[0].shape == (4, 1, 2)


def test_broadcast_over_heads_matches_per_head():
    prob = P.DRIVING
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), u_min=-1.0, u_max=1.0)
    h = 5
    x = prob.sample(B, _gen())
    terms = hocbf.terms(x, _pen((B, 1, 1)))
    top = _pen((h, B, 1), 10)
    A, b = hocbf.rows(terms, top)
    assert A.shape == (B, 5, 2) and b.shape == (h, B, 5)
    for k in range(h):
        Ak, bk = hocbf.rows(terms, top[k])
        _close(A, Ak)
        _close(b[k], bk)
    assert terms.margin(torch.zeros(h, B, 2, dtype=torch.float64), top).shape == (h, B, 1)


@pytest.mark.parametrize("mode", MODES)
def test_per_head_lower_broadcasts_with_shared_state(mode):
    prob = P.MANIPULATOR
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), autodiff=mode)
    x = prob.sample(B, _gen())
    low = _pen((3, B, 1, 1), 11)
    terms = hocbf.terms(x, low)
    assert terms.lf.shape == (3, B, 1) and terms.lg.shape == (3, B, 1, 2)
    for k in range(3):
        _close(terms.lf[k], hocbf.terms(x, low[k]).lf)


def test_unbatched_state():
    prob = P.ROBOT2D
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b))
    x = prob.sample(1, _gen())
    t = hocbf.terms(x[0], torch.tensor([0.5], dtype=torch.float64))
    assert t.psi.shape == (1,) and t.lg.shape == (1, 2)
    _close(t.lf, hocbf.terms(x, torch.tensor([[0.5]], dtype=torch.float64)).lf[0])


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("mode", MODES)
def test_gradcheck_rows_wrt_penalties(mode):
    prob = P.TRIPLE_INTEGRATOR
    con = SafetyConstraint(prob.b)
    hocbf = HOCBF(prob.system, con, class_k="cubic", u_max=2.0, autodiff=mode)
    x = prob.sample(3, _gen())
    low = _pen((3, 1, 2)).requires_grad_()
    top = _pen((2, 3, 1), 2).requires_grad_()

    def fn(low, top):
        return hocbf.rows(hocbf.terms(x, low), top)

    assert torch.autograd.gradcheck(fn, (low, top))


@pytest.mark.parametrize("mode", MODES)
def test_gradcheck_wrt_state(mode):
    prob = P.DRIVING
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), class_k="cubic", autodiff=mode)
    x = prob.sample(3, _gen()).requires_grad_()
    low = _pen((3, 1, 1))
    top = _pen((3, 1), 2)

    def fn(x):
        terms = hocbf.terms(x, low)
        return (*hocbf.rows(terms, top), terms.psi)

    assert torch.autograd.gradcheck(fn, (x,))


def test_gradients_flow_through_convenience_call():
    prob = P.ROBOT2D
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b))
    x = prob.sample(4, _gen())
    pen = _pen((4, 2)).requires_grad_()
    _, b = hocbf(x, pen)
    b.sum().backward()
    psi, lf, _ = robot_ref(x, pen.detach()[:, 0], _linear())
    # d b / d p2 = alpha(psi1) = psi1; d b / d p1 = d lf/dp1 + p2 d psi1/dp1 = lfb*1 + p2*b0
    _close(pen.grad[:, 1], psi)
    b0 = P.robot_b(x)
    lfb = psi - pen.detach()[:, 0] * b0
    _close(pen.grad[:, 0], lfb + pen.detach()[:, 1] * b0)


def test_float32_and_no_grad():
    prob = P.ROBOT2D
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b))
    x = prob.sample(B, _gen())
    p1 = _pen((B, 1))
    ref = hocbf.terms(x, p1)
    with torch.no_grad():
        t32 = hocbf.terms(x.float(), p1.float())
    assert t32.lf.dtype == torch.float32 and not t32.lf.requires_grad
    torch.testing.assert_close(t32.lf.double(), ref.lf, rtol=1e-4, atol=1e-3)
    # mixed dtypes promote
    assert hocbf.terms(x.float(), p1).lf.dtype == torch.float64


def test_inference_mode_and_inference_tensors():
    prob = P.DRIVING
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), u_max=1.0)
    x = prob.sample(B, _gen())
    p = _pen((B, 2))
    A, b = hocbf(x, p)
    with torch.inference_mode():
        xi, pi = x.clone(), p.clone()
        Ai, bi = hocbf(xi, pi)  # reverse mode cannot run here; forward mode is used
    _close(Ai, A)
    _close(bi, b)
    # inference tensors used outside inference mode
    _close(hocbf(xi, pi)[1], b)


def test_state_gradient_flows_in_both_modes():
    prob = P.ROBOT2D
    grads = []
    for mode in MODES:
        hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), autodiff=mode)
        x = prob.sample(4, _gen()).requires_grad_()
        hocbf(x, _pen((4, 2)))[1].sum().backward()
        grads.append(x.grad)
    _close(grads[0], grads[1])
    assert grads[0].abs().sum() > 0


# -------------------------------------------------------------------------------- errors
@pytest.fixture(scope="module")
def robot():
    return HOCBF(P.ROBOT2D.system, SafetyConstraint(P.ROBOT2D.b, name="obs"), u_max=1.0)


def test_error_wrong_state_dim(robot):
    with pytest.raises(
        ValueError,
        match=r"x must have shape \(\.\.\., 4\) \(state_dim\), "
        r"received \(3, 5\)",
    ):
        robot.terms(torch.zeros(3, 5, dtype=torch.float64), torch.ones(3, 1, 1))
    with pytest.raises(TypeError, match="x must be a floating-point tensor"):
        robot.terms(torch.zeros(3, 4, dtype=torch.long), torch.ones(3, 1))


def test_error_wrong_penalty_count(robot):
    x = torch.zeros(3, 4, dtype=torch.float64)
    with pytest.raises(
        ValueError,
        match=r"lower must have shape \(\.\.\., 1, 1\).*"
        r"relative degrees \(2,\); received \(3, 2\)",
    ):
        robot.terms(x, torch.ones(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="lower must hold 1 lower-order penalties"):
        robot.terms(x, None)
    with pytest.raises(ValueError, match=r"penalties must have shape \(\.\.\., 1, 2\)"):
        robot(x, torch.ones(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"leading dims of lower \(2,\) do not broadcast"):
        robot.terms(x, torch.ones(2, 1, 1, dtype=torch.float64))
    with pytest.raises(TypeError, match="lower must be a floating-point tensor"):
        robot.terms(x, [[1.0]])


def test_error_rows_arguments(robot):
    x = torch.zeros(3, 4, dtype=torch.float64)
    terms = robot.terms(x, torch.ones(3, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"leading dims of top \(2,\) do not broadcast"):
        robot.rows(terms, torch.ones(2, 1, dtype=torch.float64))
    with pytest.raises(TypeError, match="terms must be HOCBFTerms"):
        robot.rows((1, 2), torch.ones(3))
    with pytest.raises(TypeError, match="top must be a floating-point tensor"):
        robot.rows(terms, 1.0)
    bad = HOCBFTerms(*(torch.cat([t, t], 1) for t in (terms.psi, terms.lf, terms.lg, terms.alpha)))
    with pytest.raises(ValueError, match="terms hold 2 constraints but this HOCBF has 1"):
        robot.rows(bad, torch.ones(3))
    with pytest.raises(ValueError, match=r"u must be a tensor of shape \(\.\.\., 2\)"):
        terms.margin(torch.zeros(3, 3), torch.ones(3))


def test_error_relative_degree_not_found():
    prob = P.ROBOT2D
    con = SafetyConstraint(lambda x: torch.zeros_like(x[..., 0]) + 1.0, name="const")
    with pytest.raises(
        ValueError,
        match=r"could not detect the relative degree of constraint 0 "
        r"\('const'\) up to order 6",
    ):
        HOCBF(prob.system, con)
    with pytest.raises(ValueError, match="could not detect the relative degree of b up to order 3"):
        detect_relative_degree(prob.system, con.fn, max_order=3)


def test_error_given_relative_degree_too_high():
    prob = P.ROBOT2D
    con = SafetyConstraint(_speed, relative_degree=2, name="speed")
    with pytest.raises(
        ValueError,
        match=r"'speed'\) was given relative_degree=2 but the control "
        r"already appears in derivative 1",
    ):
        HOCBF(prob.system, con)


def test_error_given_relative_degree_too_low():
    # the robot's obstacle has degree 2: declared 1, its row would be A = 0 (filters nothing)
    prob = P.ROBOT2D
    con = SafetyConstraint(prob.b, relative_degree=1, name="obstacle")
    with pytest.raises(
        ValueError,
        match=r"constraint 0 \('obstacle'\) was given relative_degree=1 but the control does "
        r"not appear in derivative 1 .*detected relative degree is 2; pass relative_degree=2",
    ):
        HOCBF(prob.system, con)
    # degree 3 declared 2 on the triple integrator
    triple = P.TRIPLE_INTEGRATOR
    with pytest.raises(ValueError, match="detected relative degree is 3"):
        HOCBF(triple.system, SafetyConstraint(triple.b, relative_degree=2))
    # a constant never sees the control: the message says so instead of naming a degree
    const = SafetyConstraint(lambda x: 1.0 + 0.0 * x[..., 0], relative_degree=1, name="c")
    with pytest.raises(ValueError, match="the control does not appear up to derivative 6"):
        HOCBF(prob.system, const)


def test_error_non_finite_probe():
    prob = P.ROBOT2D
    con = SafetyConstraint(lambda x: torch.log(x[..., 0]) - 100.0)  # NaN for x < 0
    probe = -torch.ones(4, 4, dtype=torch.float64)
    with pytest.raises(ValueError, match="not finite at any of the 4 probe states"):
        HOCBF(prob.system, con, probe=probe)
    with pytest.raises(
        ValueError,
        match=r"probe must be a floating-point tensor of shape "
        r"\(N, 4\), received \(4,\)",
    ):
        HOCBF(prob.system, con, probe=torch.ones(4))
    # a valid probe works where the default normal probes partly fall outside the domain
    assert HOCBF(prob.system, con, probe=-probe).relative_degrees == (2,)


def test_error_bad_shapes_from_user_functions():
    prob = P.ROBOT2D
    with pytest.raises(
        ValueError,
        match=r"constraint 0 \('b'\): fn must map x of shape "
        r"\(32, 4\) to \(32,\), received \(32, 1\)",
    ):
        HOCBF(prob.system, SafetyConstraint(lambda x: x[..., :1], name="b"))
    from abnet.cbf import ControlAffineSystem

    sys = ControlAffineSystem(P.robot_f, P.robot_g, state_dim=4, control_dim=3)
    with pytest.raises(
        ValueError,
        match=r"g must map x of shape \(32, 4\) to \(32, 4, 3\), "
        r"received \(32, 4, 2\)",
    ):
        HOCBF(sys, SafetyConstraint(prob.b))


def test_error_constructor_arguments():
    prob = P.ROBOT2D
    con = SafetyConstraint(prob.b)
    with pytest.raises(ValueError, match="constraints must hold at least one"):
        HOCBF(prob.system, [])
    with pytest.raises(TypeError, match=r"constraints\[1\] must be a SafetyConstraint"):
        HOCBF(prob.system, [con, prob.b])
    with pytest.raises(TypeError, match="system must be a ControlAffineSystem"):
        HOCBF(None, con)
    with pytest.raises(ValueError, match=r"class_k must be one of \['cubic', 'linear'\]"):
        HOCBF(prob.system, con, class_k="quadratic")
    with pytest.raises(
        ValueError,
        match=r"one entry per order \(max relative degree 2\), "
        "received 3",
    ):
        HOCBF(prob.system, con, class_k=["linear"] * 3)
    with pytest.raises(ValueError, match=r"class_k\[1\] \(square\) is not class-K"):
        HOCBF(prob.system, con, class_k=["linear", ClassK(lambda s: s**2 - 1, "square")])
    with pytest.raises(ValueError, match=r"u_min must be <= u_max"):
        HOCBF(prob.system, con, u_min=1.0, u_max=[2.0, 0.0])
    with pytest.raises(
        ValueError,
        match=r"u_max must be a float or of shape \(2,\), "
        r"received \(3,\)",
    ):
        HOCBF(prob.system, con, u_max=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"autodiff must be one of \['reverse', 'forward'\]"):
        HOCBF(prob.system, con, autodiff="jax")


def test_error_probe_dtype_mismatch_is_explained():
    from abnet.cbf import ControlAffineSystem

    def g32(x):  # float32 constant: matmul with float64 probe states fails
        return torch.eye(2).expand(*x.shape[:-1], 2, 2) @ torch.ones(2, 2)

    def g_bad(x):
        return g32(x) @ x[..., :2, None].expand(*x.shape[:-1], 2, 2)

    sys = ControlAffineSystem(P.single_f, g_bad, state_dim=2, control_dim=2)
    with pytest.raises(
        ValueError,
        match=r"probe states of shape \(32, 2\) and dtype "
        r"torch.float64 failed \(RuntimeError",
    ):
        HOCBF(sys, SafetyConstraint(P.single_b))
    probe = torch.randn(8, 2)
    assert HOCBF(sys, SafetyConstraint(P.single_b), probe=probe).relative_degrees == (1,)


def test_rows_promote_mixed_dtypes():
    prob = P.ROBOT2D
    hocbf = HOCBF(prob.system, SafetyConstraint(prob.b), u_max=1.0)
    x = prob.sample(4, _gen()).float()
    terms = hocbf.terms(x, _pen((4, 1)).float())
    A, b = hocbf.rows(terms, _pen((4, 1)))
    assert A.dtype == b.dtype == torch.float64
    assert "relative_degrees=(2,)" in repr(hocbf)


def test_error_class_k_type():
    with pytest.raises(TypeError, match=r"class_k must be a string in \['cubic', 'linear'\]"):
        HOCBF(P.ROBOT2D.system, SafetyConstraint(P.ROBOT2D.b), class_k=3)
    with pytest.raises(ValueError, match=r"class_k \(<lambda>\) must map a tensor elementwise"):
        HOCBF(P.ROBOT2D.system, SafetyConstraint(P.ROBOT2D.b), class_k=lambda s: s.sum())
