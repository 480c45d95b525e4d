"""Batched 1-D Gaussian kernel density estimates and their modes (BNet-UP fusion)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["kde_density", "kde_mode", "scott_bandwidth"]


def scott_bandwidth(samples: Tensor) -> Tensor:
    """Kernel standard deviation by Scott's rule for 1-D data, ``n^(-1/5) * std``.

    Matches ``scipy.stats.gaussian_kde(samples, bw_method="scott")``: the kernel covariance
    is the sample covariance (``ddof = 1``) times the squared Scott factor.

    Args:
        samples: ``(n, ...)`` ``n`` samples for each of the trailing batch entries.

    Returns:
        ``(...)`` the bandwidth (kernel std) of each entry.
    """
    n = samples.shape[0]
    if n < 2:
        raise ValueError(
            f"samples needs at least 2 samples along dim 0, got shape {tuple(samples.shape)}"
        )
    return samples.std(dim=0, correction=1) * n ** (-1.0 / 5.0)


def kde_density(samples: Tensor, points: Tensor, bandwidth: Tensor | None = None) -> Tensor:
    """Evaluate 1-D Gaussian KDEs (one per batch entry) at given points.

    Args:
        samples: ``(n, ...)`` samples.
        points: ``(P, ...)`` evaluation points, batch dims as ``samples``.
        bandwidth: ``(...)`` kernel std; Scott's rule when ``None``.

    Returns:
        ``(P, ...)`` the density at each point.
    """
    if bandwidth is None:
        bandwidth = scott_bandwidth(samples)
    if samples.shape[1:] != points.shape[1:]:
        raise ValueError(
            f"points must have batch shape {tuple(samples.shape[1:])} after dim 0, "
            f"got {tuple(points.shape)}"
        )
    diff = (points.unsqueeze(1) - samples.unsqueeze(0)) / bandwidth  # (P, n, ...)
    norm = bandwidth * math.sqrt(2.0 * math.pi) * samples.shape[0]
    return torch.exp(-0.5 * diff.square()).sum(dim=1) / norm


def kde_mode(samples: Tensor, *, grid: int = 64) -> Tensor:
    """Most probable value of the KDE of each batch entry (Scott's bandwidth).

    The density is evaluated at the samples themselves and at ``grid`` points spread evenly
    between the smallest and largest sample; the best of these is returned. Entries whose
    samples are all equal (zero bandwidth) return that value.

    Args:
        samples: ``(n, ...)`` with ``n >= 2`` samples per entry, e.g. ``(heads, B, q)``
            controls of ``heads`` BarrierNets.
        grid: number of evenly spaced candidate points besides the samples.

    Returns:
        ``(...)`` the mode of each entry, e.g. ``(B, q)``.
    """
    if not isinstance(samples, Tensor):
        raise TypeError(f"samples must be a torch.Tensor, got {type(samples).__name__}")
    if grid < 0:
        raise ValueError(f"grid must be >= 0, got {grid}")
    bandwidth = scott_bandwidth(samples)
    degenerate = bandwidth <= torch.finfo(samples.dtype).tiny
    safe_bw = torch.where(degenerate, torch.ones_like(bandwidth), bandwidth)
    lo, hi = samples.amin(dim=0), samples.amax(dim=0)
    steps = torch.linspace(0.0, 1.0, grid, dtype=samples.dtype, device=samples.device)
    steps = steps.view(-1, *([1] * (samples.ndim - 1)))
    candidates = torch.cat([samples, lo + steps * (hi - lo)], dim=0)  # (n + grid, ...)
    density = kde_density(samples, candidates, safe_bw)
    best = density.argmax(dim=0, keepdim=True)
    mode = candidates.gather(0, best).squeeze(0)
    return torch.where(degenerate, samples[0], mode)
