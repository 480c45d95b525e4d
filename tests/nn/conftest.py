"""Shared systems for the nn tests: the paper's 2D robot (unicycle) and a 1D integrator."""

from __future__ import annotations

import pytest
import torch
from nn_helpers import robot_b, robot_states

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint


def robot_f(x: torch.Tensor) -> torch.Tensor:
    # unicycle x = (px, py, theta, v): (v cos theta, v sin theta, 0, 0)
    v, th = x[..., 3], x[..., 2]
    zero = torch.zeros_like(v)
    return torch.stack([v * torch.cos(th), v * torch.sin(th), zero, zero], dim=-1)


def robot_g(x: torch.Tensor) -> torch.Tensor:
    # u = (angular speed, acceleration)
    g = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
    g[2, 0] = 1.0
    g[3, 1] = 1.0
    return g.expand(*x.shape[:-1], 4, 2)


@pytest.fixture(scope="session")
def robot_hocbf() -> HOCBF:
    system = ControlAffineSystem(robot_f, robot_g, state_dim=4, control_dim=2)
    return HOCBF(system, [SafetyConstraint(robot_b, relative_degree=2, name="obstacle")])


@pytest.fixture(scope="session")
def robot_hocbf_bounded() -> HOCBF:
    system = ControlAffineSystem(robot_f, robot_g, state_dim=4, control_dim=2)
    return HOCBF(
        system, [SafetyConstraint(robot_b, relative_degree=2, name="obstacle")],
        u_min=[-2.0, -4.0], u_max=[2.0, 4.0],
    )


@pytest.fixture(scope="session")
def integrator_hocbf() -> HOCBF:
    """x' = u in 1D with two walls, relative degree 1: no lower-order penalties."""
    system = ControlAffineSystem(
        lambda x: torch.zeros_like(x),
        lambda x: torch.ones(*x.shape, 1, dtype=x.dtype, device=x.device),
        state_dim=1, control_dim=1,
    )
    walls = [SafetyConstraint(lambda x: 1.0 - x[..., 0], relative_degree=1, name="right"),
             SafetyConstraint(lambda x: 1.0 + x[..., 0], relative_degree=1, name="left")]
    return HOCBF(system, walls)


@pytest.fixture(scope="session")
def make_states():
    """robot_states(batch, seed=..., dtype=...) as a fixture (conftest is not importable)."""
    return robot_states
