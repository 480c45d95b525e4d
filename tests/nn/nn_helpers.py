"""Helpers shared by the nn tests (imported as a plain module: tests/nn is on sys.path)."""

from __future__ import annotations

import torch

from abnet.nn import ABNet

DT = torch.float64
OBSTACLE = (40.0, 15.0, 6.0)  # x0, y0, R of b = (x - x0)^2 + (y - y0)^2 - R^2


def robot_b(x: torch.Tensor) -> torch.Tensor:
    """The 2D robot's obstacle barrier b(x), (..., 4) -> (...)."""
    x0, y0, r = OBSTACLE
    return (x[..., 0] - x0) ** 2 + (x[..., 1] - y0) ** 2 - r**2


def scramble(model: ABNet, *, seed: int, scale: float = 8.0) -> ABNet:
    """Random, large head outputs so that the HOCBF constraints are often active."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype))
        model.trunk.weights[-1].mul_(scale)
    return model


def observations(batch: int, *, seed: int, heads: int | None = None) -> torch.Tensor:
    """Random observations ``(batch, 5)``, or ``(heads, batch, 5)`` per head."""
    gen = torch.Generator().manual_seed(seed)
    shape = (batch, 5) if heads is None else (heads, batch, 5)
    return torch.randn(shape, generator=gen, dtype=DT)


def robot_states(batch: int, *, seed: int, dtype=torch.float64) -> torch.Tensor:
    """Random safe states around the obstacle (b >= 0)."""
    gen = torch.Generator().manual_seed(seed)
    x0, y0, r = OBSTACLE
    ang = torch.rand(batch, generator=gen, dtype=dtype) * 2 * torch.pi
    rad = r + 0.2 + 10.0 * torch.rand(batch, generator=gen, dtype=dtype)
    th = (torch.rand(batch, generator=gen, dtype=dtype) * 2 - 1) * torch.pi
    v = 0.5 + 2.0 * torch.rand(batch, generator=gen, dtype=dtype)
    return torch.stack([x0 + rad * torch.cos(ang), y0 + rad * torch.sin(ang), th, v], dim=-1)
