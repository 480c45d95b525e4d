"""The driving HOCBF keeps b >= 0 where the lane edge and the parked car leave no room."""

from __future__ import annotations

import pytest
import torch

from abnet.envs.driving import (
    Obstacle,
    Road,
    VehicleParams,
    driving_hocbf,
    obstacle_barrier,
    rk4_step,
)
from abnet.qp import solve_qp

# Penalties (p_1 per constraint, p_2 per constraint) and reference control a trained
# --quick BNet gave at the state below, where it crashed with the earlier QP solver.
LOWER = torch.tensor([[[2.7553842067718506], [3.5908257961273193], [3.7406418323516846]]])
TOP = torch.tensor([[2.717568874359131, 3.0846121311187744, 3.228590488433838]])
U_REF = torch.tensor([[0.04121687263250351, 0.015300221741199493]])


def _one(value: float) -> torch.Tensor:
    return torch.tensor([value])


def test_qp_keeps_obstacle_row_at_lane_corner():
    # The car stands at the left lane limit (d = 3) against the parked car (b ~ 1e-4, v ~ 0):
    # the obstacle and lane rows are nearly parallel and their bounds ~1e-5, next to a
    # control-bound row of 72. The earlier solver accepted u_ref there (HOCBF margin -0.03)
    # and b went negative within the step.
    x = torch.tensor([[23.513111114501953, 2.999995708465576, 0.19916386902332306,
                       0.00023900606902316213, -0.45078980922698975]])
    road = Road(torch.tensor([[45.337677001953125, 82.68140411376953, 145.26922607421875]]),
                torch.tensor([[0.0, 0.005571549758315086, 0.0, 0.0]]), torch.tensor([8.0]))
    obstacle = Obstacle(_one(23.79946517944336), _one(1.020565390586853), _one(2.0),
                        torch.ones(1, 3), torch.ones(1, 3))
    hocbf = driving_hocbf(road, obstacle, barrier_margin=0.0)
    terms = hocbf.terms(x, LOWER)
    A, b = hocbf.rows(terms, TOP)
    u, info = solve_qp(None, -U_REF, A, b, return_info=True)
    assert bool(info.feasible.all())
    margin = terms.margin(u, TOP)[0, 0]
    assert margin >= -1e-6, f"obstacle HOCBF row violated by the QP solution: {margin}"
    _, b_min = rk4_step(x, u, road, VehicleParams(), 0.1, substeps=20,
                        barrier=lambda z: obstacle_barrier(z, obstacle))
    assert b_min.min() >= 0, f"b crossed 0 within the step: {b_min}"


def test_closed_loop_stops_short_of_blocked_gap():
    # Parked cars at d0 in [1.0, 1.5] with the lane limit at d = 3: the gap on the left is
    # at most R = 2 wide. A reference that pushes forward and left drives each car into that
    # corner; it must stop with b > 0 (without a margin b reached -5e-6 through float32
    # rounding at d0 = 1.0, which counts as a crash).
    n = 8
    road = Road.straight(n)
    obstacle = Obstacle(torch.full((n,), 25.0), torch.linspace(1.0, 1.5, n),
                        torch.full((n,), 2.0), torch.ones(n, 3), torch.ones(n, 3))
    hocbf = driving_hocbf(road, obstacle)
    x = torch.zeros(n, 5)
    x[:, 1], x[:, 3] = 2.5, 8.0
    lower, top = LOWER.expand(n, 3, 1), TOP.expand(n, 3)
    u_ref = torch.tensor([0.5, 0.05]).expand(n, 2)
    low = torch.full((n,), float("inf"))
    for _ in range(100):
        terms = hocbf.terms(x, lower)
        u = solve_qp(None, -u_ref, *hocbf.rows(terms, top))
        x, b_min = rk4_step(x, u, road, VehicleParams(), 0.1, substeps=5,
                            barrier=lambda z: obstacle_barrier(z, obstacle))
        low = torch.minimum(low, b_min)
    assert (low > 0).all(), f"b crossed 0: {low}"
    assert (x[:, 0] < obstacle.s0).all()  # stopped behind the obstacle, did not squeeze past


def test_barrier_margin_is_checked():
    road, n = Road.straight(1), torch.zeros(1)
    obstacle = Obstacle(n + 30.0, n, n + 2.0, torch.ones(1, 3), torch.ones(1, 3))
    with pytest.raises(ValueError, match="barrier_margin"):
        driving_hocbf(road, obstacle, barrier_margin=-0.1)
