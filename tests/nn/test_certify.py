"""The safety certificate: every HOCBF condition (ψ_i >= 0, QP feasibility, margin) per sample."""

from __future__ import annotations

import pytest
import torch
from nn_helpers import DT, OBSTACLE, observations, robot_b, scramble

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint
from abnet.nn import FAILURES, ABNet, Certificate, certify
from abnet.qp import solve_qp


def _near_and_fast(v: float) -> torch.Tensor:
    # 7 m from the obstacle centre, heading straight at it: b = 49 - 36 = 13, b' = -14 v
    x0, y0, _ = OBSTACLE
    return torch.tensor([[x0 - 7.0, y0, 0.0, v]], dtype=DT)


def _filter(hocbf: HOCBF, x: torch.Tensor, pen: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The HOCBF-QP min |u|^2 (u_ref = 0) at x with fixed penalties p_1 = p_2 = pen."""
    lower, top = pen.expand(x.shape[0], 1, 1), pen.expand(x.shape[0], 1)
    terms = hocbf.terms(x, lower)
    A, b = hocbf.rows(terms, top)
    u, info = solve_qp(None, torch.zeros_like(x[..., :2]), A, b, return_info=True)
    return u, lower, top, info.feasible


def test_counterexample_margin_ok_but_psi_1_negative(robot_hocbf):
    # Near and fast: every QP is feasible and every margin >= 0, yet b becomes negative.
    pen = torch.ones(1, dtype=DT)
    x = _near_and_fast(20.0)
    u, lower, top, feasible = _filter(robot_hocbf, x, pen)
    cert = certify(robot_hocbf, x, u, lower, top, qp_feasible=feasible)
    assert isinstance(cert, Certificate)
    assert bool(feasible.all()) and float(cert.margin.min()) >= -1e-9  # the old "certified"
    torch.testing.assert_close(cert.psi[0, 0], torch.tensor([13.0, -14 * 20.0 + 13.0], dtype=DT))
    assert FAILURES[int(cert.failed[0])] == "psi" and not bool(cert.holds[0])
    assert "psi_1 = -267 < 0" in cert.explain(0)
    # closed loop (explicit Euler, dt = 1 ms) of this state and of a slow one inside every set
    # (psi_1 >= 0): the margins stay >= 0 in both, b goes below 0 only from the fast one
    x = torch.cat([x, _near_and_fast(0.5)])
    u, lower, top, feasible = _filter(robot_hocbf, x, pen)
    holds = certify(robot_hocbf, x, u, lower, top, qp_feasible=feasible).holds
    assert holds.tolist() == [False, True]
    dt, b_min, margin_min = 1e-3, torch.full((2,), torch.inf, dtype=DT), float("inf")
    for _ in range(300):
        u, lower, top, feasible = _filter(robot_hocbf, x, pen)
        margin_min = min(margin_min, float(certify(robot_hocbf, x, u, lower, top).margin.min()))
        x = x + dt * robot_hocbf.system.dynamics(x, u)
        b_min = torch.minimum(b_min, robot_b(x))
    assert margin_min >= -1e-9
    assert float(b_min[0]) < -10.0
    assert float(b_min[1]) >= -1e-6  # Euler's O(dt^2) per step, no more


def test_abnet_is_not_certified_near_and_fast(robot_hocbf):
    # an ABNet at the counterexample state: QPs feasible, margin >= 0, but not certified
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=3, dtype=DT)
    x, z = _near_and_fast(20.0), observations(1, seed=1)
    u, info = model(x, z, return_info=True)
    assert bool(info.qp.feasible.all()) and float(info.certificate.margin.min()) >= -1e-9
    assert info.certified is False
    assert FAILURES[int(info.certificate.failed[0])] == "psi"
    _, info = model(_near_and_fast(0.5), z, return_info=True)
    assert info.certified is True and info.certificate.explain(0).startswith("holds")


def test_certificate_matches_hand_derived_conditions(robot_hocbf_bounded, make_states):
    hocbf = robot_hocbf_bounded
    model = scramble(ABNet(hocbf, 5, hidden=(16, 8), heads=4, dtype=DT), seed=3)
    x = make_states(300, seed=4)
    x[:40, 3] *= 8.0  # fast: psi_1 < 0 at some states
    x[40:60, :2] = torch.tensor(OBSTACLE[:2], dtype=DT) + 0.5 * x[40:60, :2].sin()  # b < 0
    z = observations(300, seed=5)
    u, info = model(x, z, return_info=True)
    cert = info.certificate
    # ψ_0 = b, ψ_1 = b' + p_1 b with b' = 2 (dx v cos θ + dy v sin θ), written out by hand
    dx, dy = x[:, 0] - OBSTACLE[0], x[:, 1] - OBSTACLE[1]
    b = dx**2 + dy**2 - OBSTACLE[2] ** 2
    b_dot = 2 * x[:, 3] * (dx * x[:, 2].cos() + dy * x[:, 2].sin())
    psi_1 = b_dot + info.lower[:, 0, 0] * b
    torch.testing.assert_close(cert.psi[:, 0], torch.stack([b, psi_1], -1))
    feasible = info.qp.feasible.all(0)
    terms = hocbf.terms(x, info.lower)  # the documented tolerance scale of the margin
    scale = (1 + terms.lf.abs() + (terms.lg * u[:, None]).abs().sum(-1)
             + (info.fused_top * terms.alpha).abs())
    margin_ok = (cert.margin >= -1e-7 * scale)[:, 0]
    expected = torch.where(~margin_ok, 4, 0)
    for code, bad in ((3, ~feasible), (2, psi_1 < 0), (1, b < 0)):  # the first failure wins
        expected = torch.where(bad, code, expected)
    assert torch.equal(cert.failed, expected)
    counts = torch.bincount(cert.failed, minlength=len(FAILURES)).tolist()
    assert counts[0] > 0 and counts[1] > 0 and counts[2] > 0  # not vacuous
    assert info.certified is False and torch.equal(cert.holds, cert.failed == 0)
    # certify() gives the same certificate as the forward pass
    again = certify(hocbf, x, u, info.lower, info.fused_top, qp_feasible=feasible)
    assert torch.equal(again.failed, cert.failed)
    torch.testing.assert_close(again.psi, cert.psi, rtol=0, atol=0)


def _wall_and_speed() -> HOCBF:
    # double integrator (position, velocity): wall at 1 (degree 2), speed limit 2 (degree 1)
    system = ControlAffineSystem(
        lambda x: torch.stack([x[..., 1], torch.zeros_like(x[..., 0])], -1),
        lambda x: torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(*x.shape[:-1], 2, 1),
        state_dim=2, control_dim=1,
    )
    return HOCBF(system, [SafetyConstraint(lambda x: 1.0 - x[..., 0], name="wall"),
                          SafetyConstraint(lambda x: 2.0 - x[..., 1], name="speed")])


@pytest.mark.parametrize("mode", ["grad", "inference"])
def test_failure_codes_in_order_and_mixed_degrees(mode):
    hocbf = _wall_and_speed()
    assert hocbf.relative_degrees == (2, 1)
    # p_1 = 2: wall psi_0 = 1 - p, psi_1 = -v + 2 (1 - p); speed psi_0 = 2 - v
    x = torch.tensor([[0.0, 0.5], [1.5, 0.0], [0.5, 1.5], [0.0, 0.5], [0.0, 0.5],
                      [float("nan"), 0.0]], dtype=DT)
    u = torch.tensor([[0.0], [0.0], [0.0], [0.0], [5.0], [0.0]], dtype=DT)
    lower, top = torch.full((6, 2, 1), 2.0, dtype=DT), torch.full((6, 2), 1.0, dtype=DT)
    feasible = torch.tensor([True, True, True, False, True, True])
    with torch.inference_mode(mode == "inference"):
        cert = certify(hocbf, x, u, lower, top, qp_feasible=feasible)
    assert [FAILURES[c] for c in cert.failed.tolist()] == ["none", "b", "psi", "qp", "margin", "b"]
    nan = float("nan")
    torch.testing.assert_close(
        cert.psi[:3], torch.tensor([[[1.0, 1.5], [1.5, nan]], [[-0.5, -1.0], [2.0, nan]],
                                    [[0.5, -0.5], [0.5, nan]]], dtype=DT), equal_nan=True)
    # the wall's margin at row 4: psi_1' + p_2 psi_1 = -u - p_1 v + psi_1 = -5 - 1 + 1.5
    assert float(cert.margin[4, 0]) == pytest.approx(-4.5)
    assert "constraint 0 ('wall') has psi_0 = -0.5 < 0, outside the safe set" in cert.explain(1)
    assert "constraint 0 ('wall') has psi_1 = -0.5 < 0" in cert.explain(2)
    assert "fails (qp)" in cert.explain(3)
    assert "constraint 0 ('wall') has HOCBF margin -4.5 < 0" in cert.explain(4)
    # without qp_feasible the QP condition is not checked; with tol = 0.6 row 2's psi_1 = -0.5
    # passes and its margin (-u - 2 v + psi_1 = -3.5) is the next condition that fails
    assert FAILURES[int(certify(hocbf, x, u, lower, top).failed[3])] == "none"
    assert FAILURES[int(certify(hocbf, x, u, lower, top, tol=0.6).failed[2])] == "margin"


def test_per_head_lower_has_no_fused_certificate(robot_hocbf):
    # heads with their own psi_1 give the fused control no common set to certify
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, lower="per_head", dtype=DT)
    _, info = model(_near_and_fast(0.5), observations(1, seed=2), return_info=True)
    assert info.certificate is None and info.certified is False
