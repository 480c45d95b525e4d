"""Known-answer problems for abnet.cbf: the paper's systems (Appendix B) and small examples.

Each problem has batched torch f, g, b and a state sampler. The hand-derived HOCBF terms these
are checked against live in test_hocbf.py, written independently of the library.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from abnet.cbf import ControlAffineSystem


@dataclass(frozen=True)
class Problem:
    system: ControlAffineSystem
    b: Callable[[Tensor], Tensor]
    sample: Callable[[int, torch.Generator], Tensor]
    degree: int


def _const_g(rows: list[list[float]]) -> Callable[[Tensor], Tensor]:
    def g(x: Tensor) -> Tensor:
        mat = torch.tensor(rows, dtype=x.dtype, device=x.device)
        return mat.expand(*x.shape[:-1], *mat.shape)

    return g


def _uniform(low: list[float], high: list[float]) -> Callable[[int, torch.Generator], Tensor]:
    lo = torch.tensor(low, dtype=torch.float64)
    hi = torch.tensor(high, dtype=torch.float64)

    def sample(count: int, gen: torch.Generator) -> Tensor:
        return lo + (hi - lo) * torch.rand(count, lo.numel(), generator=gen, dtype=torch.float64)

    return sample


# --- B.1: 2D robot (unicycle) x = (px, py, theta, v), u = (angular speed, acceleration) ----------
ROBOT = {"x0": 32.0, "y0": 25.0, "R": 6.0}


def robot_f(x: Tensor) -> Tensor:
    th, v = x[..., 2], x[..., 3]
    zero = torch.zeros_like(v)
    return torch.stack([v * torch.cos(th), v * torch.sin(th), zero, zero], dim=-1)


robot_g = _const_g([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


def robot_b(x: Tensor) -> Tensor:
    return (x[..., 0] - ROBOT["x0"]) ** 2 + (x[..., 1] - ROBOT["y0"]) ** 2 - ROBOT["R"] ** 2


ROBOT2D = Problem(
    ControlAffineSystem(robot_f, robot_g, state_dim=4, control_dim=2),
    robot_b,
    _uniform([0.0, 0.0, -math.pi, 0.0], [50.0, 50.0, math.pi, 5.0]),
    2,
)

# --- B.2: two-link manipulator x = (theta1, omega1, theta2, omega2), u = joint accelerations -----
MANIP = {"l1": 1.0, "l2": 0.8, "x0": 0.9, "y0": 1.1, "R": 0.3}


def manip_f(x: Tensor) -> Tensor:
    zero = torch.zeros_like(x[..., 0])
    return torch.stack([x[..., 1], zero, x[..., 3], zero], dim=-1)


manip_g = _const_g([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])


def manip_b(x: Tensor) -> Tensor:
    t1, t2 = x[..., 0], x[..., 2]
    px = MANIP["l1"] * torch.cos(t1) + MANIP["l2"] * torch.cos(t2)
    py = MANIP["l1"] * torch.sin(t1) + MANIP["l2"] * torch.sin(t2)
    return (px - MANIP["x0"]) ** 2 + (py - MANIP["y0"]) ** 2 - MANIP["R"] ** 2


MANIPULATOR = Problem(
    ControlAffineSystem(manip_f, manip_g, state_dim=4, control_dim=2),
    manip_b,
    _uniform([-math.pi, -2.0, -math.pi, -2.0], [math.pi, 2.0, math.pi, 2.0]),
    2,
)

# --- B.3: curvilinear (Frenet) kinematic bicycle x = (s, d, mu, v, delta), u = (accel, steer rate)
DRIVE = {"lr": 1.6, "lf": 1.1, "kappa": 0.05, "s0": 20.0, "d0": 0.5, "R": 2.5}


def drive_f(x: Tensor) -> Tensor:
    d, mu, v, delta = x[..., 1], x[..., 2], x[..., 3], x[..., 4]
    lr, lf, kappa = DRIVE["lr"], DRIVE["lf"], DRIVE["kappa"]
    beta = torch.atan(lr / (lr + lf) * torch.tan(delta))
    s_dot = v * torch.cos(mu + beta) / (1.0 - d * kappa)
    d_dot = v * torch.sin(mu + beta)
    mu_dot = v / lr * torch.sin(beta) - kappa * s_dot
    zero = torch.zeros_like(v)
    return torch.stack([s_dot, d_dot, mu_dot, zero, zero], dim=-1)


drive_g = _const_g([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


def drive_b(x: Tensor) -> Tensor:
    return (x[..., 0] - DRIVE["s0"]) ** 2 + (x[..., 1] - DRIVE["d0"]) ** 2 - DRIVE["R"] ** 2


DRIVING = Problem(
    ControlAffineSystem(drive_f, drive_g, state_dim=5, control_dim=2),
    drive_b,
    _uniform([0.0, -1.5, -0.5, 0.5, -0.5], [40.0, 1.5, 0.5, 12.0, 0.5]),
    2,
)

# --- relative degree 1: single integrator in the plane, x = (px, py), u = velocity --------------
DISK = {"cx": 0.3, "cy": -0.2, "r": 2.0}


def single_f(x: Tensor) -> Tensor:
    return torch.zeros_like(x)


single_g = _const_g([[1.0, 0.0], [0.0, 1.0]])


def single_b(x: Tensor) -> Tensor:
    # stay inside a disk
    return DISK["r"] ** 2 - (x[..., 0] - DISK["cx"]) ** 2 - (x[..., 1] - DISK["cy"]) ** 2


SINGLE_INTEGRATOR = Problem(
    ControlAffineSystem(single_f, single_g, state_dim=2, control_dim=2),
    single_b,
    _uniform([-2.0, -2.0], [2.0, 2.0]),
    1,
)

# --- relative degree 3: triple integrator x = (p, v, a), u = jerk; b = 1 - p^2 -----------------


def triple_f(x: Tensor) -> Tensor:
    return torch.stack([x[..., 1], x[..., 2], torch.zeros_like(x[..., 0])], dim=-1)


triple_g = _const_g([[0.0], [0.0], [1.0]])


def triple_b(x: Tensor) -> Tensor:
    return 1.0 - x[..., 0] ** 2


TRIPLE_INTEGRATOR = Problem(
    ControlAffineSystem(triple_f, triple_g, state_dim=3, control_dim=1),
    triple_b,
    _uniform([-0.9, -1.0, -1.0], [0.9, 1.0, 1.0]),
    3,
)
