"""Helpers shared by the nn tests (imported as a plain module: tests/nn is on sys.path)."""

from __future__ import annotations

import torch

from abnet.nn import ABNet

DT = torch.float64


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
