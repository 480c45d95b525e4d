import math

import pytest
import torch

from abnet.envs.driving import (
    Obstacle,
    Road,
    VehicleParams,
    obstacle_barrier,
    rk4_step,
    vehicle_drift,
    vehicle_input,
)

F64 = torch.float64
P = VehicleParams(l_r=1.5, l_f=1.3)


def _state(*rows):
    return torch.tensor(rows, dtype=F64)


def test_straight_road_closed_form():
    # κ = 0, δ = 0, constant u1: s, d are quadratic in t, which RK4 integrates exactly.
    road = Road.straight(2, dtype=F64)
    x0 = _state([0.0, 0.2, 0.1, 5.0, 0.0], [3.0, -0.4, -0.2, 7.0, 0.0])
    a = torch.tensor([0.5, -1.0], dtype=F64)
    u = torch.stack([a, torch.zeros(2, dtype=F64)], -1)
    x = x0
    for _ in range(20):
        x, _ = rk4_step(x, u, road, P, 0.1)
    t = 2.0
    dist = x0[:, 3] * t + 0.5 * a * t**2
    mu = x0[:, 2]
    torch.testing.assert_close(x[:, 0], x0[:, 0] + torch.cos(mu) * dist, rtol=0, atol=1e-10)
    torch.testing.assert_close(x[:, 1], x0[:, 1] + torch.sin(mu) * dist, rtol=0, atol=1e-10)
    torch.testing.assert_close(x[:, 2], mu, rtol=0, atol=1e-12)
    torch.testing.assert_close(x[:, 3], x0[:, 3] + a * t, rtol=0, atol=1e-10)


def test_steady_turn_follows_an_arc():
    # Steady cornering on a circle: μ = -β with sin β = κ l_r keeps d = 0 and ṡ = v.
    kappa = torch.tensor([1 / 50, -1 / 40], dtype=F64)
    road = Road.constant(kappa)
    beta = torch.asin(kappa * P.l_r)
    delta = torch.atan((P.l_r + P.l_f) / P.l_r * torch.tan(beta))
    x = torch.stack(
        [
            torch.zeros(2, dtype=F64),
            torch.zeros(2, dtype=F64),
            -beta,
            torch.full_like(beta, 8.0),
            delta,
        ],
        -1,
    )
    for _ in range(50):
        x, _ = rk4_step(x, torch.zeros(2, 2, dtype=F64), road, P, 0.1)
    torch.testing.assert_close(x[:, 1], torch.zeros(2, dtype=F64), rtol=0, atol=1e-9)
    torch.testing.assert_close(x[:, 0], torch.full((2,), 40.0, dtype=F64), rtol=0, atol=1e-9)


def _cartesian_bicycle(z, u, p):
    # z = (X, Y, ψ, v, δ): the world-frame kinematic bicycle.
    beta = torch.atan(p.l_r / (p.l_r + p.l_f) * torch.tan(z[4]))
    return torch.stack(
        [
            z[3] * torch.cos(z[2] + beta),
            z[3] * torch.sin(z[2] + beta),
            z[3] / p.l_r * torch.sin(beta),
            u[0],
            u[1],
        ]
    )


@pytest.mark.parametrize("kappa", [1 / 30, -1 / 45])
def test_frenet_matches_cartesian_on_a_circle(kappa):
    # Integrate the same manoeuvre in world coordinates and map it to (s, d, μ) on a
    # circle of curvature κ centred at (0, 1/κ): the curvilinear model must agree.
    road = Road.constant(torch.tensor([kappa], dtype=F64))
    x = _state([0.0, 0.3, 0.05, 6.0, 0.0])
    z = torch.tensor([0.0, 0.3, 0.05, 6.0, 0.0], dtype=F64)
    h, r = 0.01, 1 / kappa
    for k in range(300):
        u = torch.tensor([0.5 * math.sin(0.02 * k), 0.3 * math.cos(0.03 * k)], dtype=F64)
        x, _ = rk4_step(x, u[None], road, P, h)
        k1 = _cartesian_bicycle(z, u, P)
        k2 = _cartesian_bicycle(z + 0.5 * h * k1, u, P)
        k3 = _cartesian_bicycle(z + 0.5 * h * k2, u, P)
        k4 = _cartesian_bicycle(z + h * k3, u, P)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    rx, ry = z[0], z[1] - r
    dist = torch.hypot(rx, ry)
    d = r - math.copysign(1.0, r) * dist
    phi = torch.atan2(kappa * z[0], 1 - kappa * z[1])
    s = phi / kappa
    mu = z[2] - phi
    torch.testing.assert_close(x[0, :3], torch.stack([s, d, mu]), rtol=0, atol=1e-7)


def test_piecewise_curvature_lookup_broadcasts():
    road = Road(
        breaks=torch.tensor([[10.0, 20.0], [5.0, 6.0]]),
        kappa=torch.tensor([[0.0, 0.02, -0.01], [0.01, 0.0, 0.03]]),
        width=torch.tensor([8.0, 8.0]),
    )
    s = torch.tensor([[9.9, 10.0, 25.0], [4.0, 5.5, 100.0]])
    expected = torch.tensor([[0.0, 0.02, -0.01], [0.01, 0.0, 0.03]])
    torch.testing.assert_close(road.curvature(s), expected)
    # run axis first with extra trailing axes (as the HOCBF adds)
    torch.testing.assert_close(
        road.curvature(s[:, :, None].expand(2, 3, 4)), expected[:, :, None].expand(2, 3, 4)
    )
    x = torch.zeros(2, 3, 5)
    x[..., 0] = s
    x[..., 3] = 1.0
    assert vehicle_drift(x, road, P).shape == (2, 3, 5)


def test_centerline_of_circle_lies_on_circle():
    kappa = 1 / 40
    road = Road.constant(torch.tensor([kappa, 0.0], dtype=F64))
    sigma = torch.arange(-5.0, 60.0, 1.0, dtype=F64)
    x, y, th = road.centerline(torch.tensor([3.0, 3.0], dtype=F64), sigma)
    torch.testing.assert_close(
        torch.hypot(x[0], y[0] - 40.0), torch.full_like(sigma, 40.0), rtol=0, atol=1e-9
    )
    torch.testing.assert_close(th[0], sigma * kappa, rtol=0, atol=1e-12)
    torch.testing.assert_close(x[1], sigma, rtol=0, atol=1e-12)
    torch.testing.assert_close(y[1], torch.zeros_like(sigma), rtol=0, atol=0)


def test_substeps_report_the_minimum_barrier():
    road = Road.straight(1, dtype=F64)
    ob = Obstacle(
        *(torch.tensor([v], dtype=F64) for v in (10.0, 0.0, 2.0)),
        size=torch.tensor([[4.5, 1.8, 1.5]], dtype=F64),
        color=torch.zeros(1, 3, dtype=F64),
    )
    x = _state([6.0, 0.0, 0.0, 10.0, 0.0])  # passes straight through the obstacle in 1 s
    u = torch.zeros(1, 2, dtype=F64)
    _, b1 = rk4_step(x, u, road, P, 1.0, substeps=1, barrier=lambda z: obstacle_barrier(z, ob))
    _, b10 = rk4_step(x, u, road, P, 1.0, substeps=10, barrier=lambda z: obstacle_barrier(z, ob))
    assert float(b1) == pytest.approx(36.0 - 4.0)  # end point s = 16 only
    assert float(b10) == pytest.approx(-4.0)  # s = 10 at the 4th substep


def test_input_matrix_and_errors():
    g = vehicle_input(torch.zeros(3, 5))
    assert g.shape == (3, 5, 2)
    assert g[0, 3, 0] == 1 and g[0, 4, 1] == 1 and g.sum() == 6
    road = Road.straight(1)
    with pytest.raises(ValueError, match=r"u must have shape \(1, 2\)"):
        rk4_step(torch.zeros(1, 5), torch.zeros(1, 3), road, P, 0.1)
    with pytest.raises(ValueError, match="substeps must be >= 1"):
        rk4_step(torch.zeros(1, 5), torch.zeros(1, 2), road, P, 0.1, substeps=0)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 5\)"):
        rk4_step(torch.zeros(1, 4), torch.zeros(1, 2), road, P, 0.1)
    with pytest.raises(ValueError, match="l_r and l_f must be positive"):
        VehicleParams(l_r=0.0)
    with pytest.raises(ValueError, match=r"breaks must have shape \(N, K-1\)"):
        Road(torch.zeros(2, 2), torch.zeros(2, 2), torch.zeros(2))


def test_hocbf_rows_match_hand_derivatives():
    pytest.importorskip("abnet.cbf")
    from abnet.envs.driving import driving_hocbf

    n = 3
    road = Road.straight(n, dtype=F64)
    ob = Obstacle(
        torch.tensor([20.0, 25.0, 30.0], dtype=F64),
        torch.tensor([0.5, -1.0, 0.1], dtype=F64),
        torch.full((n,), 2.0, dtype=F64),
        torch.ones(n, 3, dtype=F64),
        torch.ones(n, 3, dtype=F64),
    )
    hocbf = driving_hocbf(road, ob, P, lane_margin=1.0)
    assert hocbf.relative_degrees == (2, 2, 2)
    x = torch.tensor(
        [[0.0, 0.0, 0.0, 6.0, 0.0], [2.0, 0.3, 0.0, 8.0, 0.0], [5.0, -0.2, 0.0, 4.0, 0.0]],
        dtype=F64,
    )
    terms = hocbf.terms(x, torch.ones(n, 3, 1, dtype=F64))
    # At μ = δ = 0 on a straight road: ∂ḃ/∂v = 2(s - s0), ∂ḃ/∂δ = 2(d - d0) v l_r / (l_r + l_f).
    ratio = P.l_r / (P.l_r + P.l_f)
    expected = torch.stack([2 * (x[:, 0] - ob.s0), 2 * (x[:, 1] - ob.d0) * x[:, 3] * ratio], -1)
    torch.testing.assert_close(terms.lg[:, 0], expected, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        terms.lg[:, 1], torch.stack([torch.zeros(n, dtype=F64), -x[:, 3] * ratio], -1)
    )
    a, b = hocbf.rows(terms, torch.ones(n, 3, dtype=F64))
    assert a.shape == (n, 7, 2) and b.shape == (n, 7)
