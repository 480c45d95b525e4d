"""Training / validation splits of trajectory datasets."""

from __future__ import annotations

import torch

from ._dataset import TrajectoryDataset

__all__ = ["split_every", "split_trajectories"]


def _check(dataset: object) -> TrajectoryDataset:
    if not isinstance(dataset, TrajectoryDataset):
        raise TypeError(f"dataset must be a TrajectoryDataset, received {type(dataset).__name__}")
    return dataset


def split_every(
    dataset: TrajectoryDataset, k: int = 10
) -> tuple[TrajectoryDataset, TrajectoryDataset]:
    """Interleaved split: every k-th row (rows 0, k, 2k, ...) goes to validation.

    This is how the authors' 2D-robot files were made (the validation file holds every tenth
    row of the stacked trajectories). Both splits carry the training split's statistics.

    Args:
        dataset: the full dataset.
        k: period, >= 2.

    Returns:
        ``(train, valid)``.
    """
    dataset = _check(dataset)
    if isinstance(k, bool) or not isinstance(k, int) or k < 2:
        raise ValueError(f"k must be an int >= 2, received {k!r}")
    valid = torch.zeros(len(dataset), dtype=torch.bool)
    valid[::k] = True
    train = dataset.select(~valid).with_stats()
    return train, dataset.select(valid).with_stats(train.stats)


def split_trajectories(
    dataset: TrajectoryDataset, valid_fraction: float = 0.1, *, seed: int = 0
) -> tuple[TrajectoryDataset, TrajectoryDataset]:
    """Held-out split: a seeded random ``valid_fraction`` of whole trajectories is validation.

    Both splits carry the training split's statistics.

    Args:
        dataset: the full dataset (at least 2 trajectories).
        valid_fraction: share of trajectories in validation, in (0, 1); at least one
            trajectory goes to each side.
        seed: seed of the permutation.

    Returns:
        ``(train, valid)``.
    """
    dataset = _check(dataset)
    if not isinstance(valid_fraction, float) or not 0.0 < valid_fraction < 1.0:
        raise ValueError(f"valid_fraction must be a float in (0, 1), received {valid_fraction!r}")
    ids = dataset.trajectories
    if ids.numel() < 2:
        raise ValueError(f"dataset must hold at least 2 trajectories, received {ids.numel()}")
    gen = torch.Generator().manual_seed(int(seed))
    perm = ids[torch.randperm(ids.numel(), generator=gen)]
    n_valid = min(max(1, round(valid_fraction * ids.numel())), ids.numel() - 1)
    valid = torch.isin(dataset.trajectory_ids, perm[:n_valid])
    train = dataset.select(~valid).with_stats()
    return train, dataset.select(valid).with_stats(train.stats)
