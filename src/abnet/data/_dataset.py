"""Labelled expert trajectories, their normalisation statistics and (de)serialisation."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ._layouts import LAYOUTS

__all__ = ["NormStats", "ReferenceTrajectory", "TrajectoryDataset", "select_test_trajectory"]

_FORMAT = "abnet.TrajectoryDataset/1"


# The largest magnitude a data column may hold. The tasks' physical ranges are far below it
# (positions tens of metres, speeds a few m/s, angles a few radians, controls O(1-10)); a
# value above it is a unit or export error, and in the QP layers it would swamp the
# solver's tolerances long before it overflowed.
MAX_MAGNITUDE = 1e6


def check_values(source: str, name: str, data: np.ndarray, columns: list[str] | None = None,
                 *, bound: float = MAX_MAGNITUDE) -> np.ndarray:
    """``data`` (N, d) as float64 when it is a real, finite, bounded matrix, else a ValueError.

    The error names ``source`` (the file), the array, the column (by name where ``columns``
    gives the names) and the first bad row.

    Args:
        source: the file the array comes from.
        name: the array (e.g. ``"inputs"``, or the ``.mat`` variable).
        data: the array, (N, d).
        columns: the d column names, or ``None`` (then "column j").
        bound: the largest magnitude allowed.
    """
    if np.iscomplexobj(data):
        part = np.abs(np.imag(data)) > 0 if data.ndim == 2 else None
        where = ""
        if part is not None and part.any():
            row, col = (int(i) for i in np.argwhere(part)[0])
            where = f" ({_column(name, columns, col)}, row {row}: {data[row, col]!r})"
        raise ValueError(f"{source}: {name} holds complex values{where}; the data must be "
                         "real")
    if not (np.issubdtype(data.dtype, np.floating) or np.issubdtype(data.dtype, np.integer)):
        raise ValueError(f"{source}: {name} must hold real numbers, received dtype {data.dtype}")
    if data.ndim != 2:
        raise ValueError(f"{source}: {name} must be a matrix (rows, columns), received shape "
                         f"{data.shape}")
    if columns is not None and data.shape[1] != len(columns):
        raise ValueError(f"{source}: {name} must have {len(columns)} columns "
                         f"({', '.join(columns)}), received {data.shape[1]}")
    data = data.astype(np.float64, copy=False)
    bad = ~np.isfinite(data) | (np.abs(np.nan_to_num(data, nan=0.0, posinf=np.inf,
                                                     neginf=np.inf)) > bound)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        value = data[row, col]
        what = "a non-finite value" if not np.isfinite(value) else f"|x| > {bound:g}"
        raise ValueError(f"{source}: {name} {_column(name, columns, col)} holds {what} "
                         f"({value!r}) at row {row} (first bad row; {int(bad.any(1).sum())} "
                         "bad rows)")
    return data


def _column(name: str, columns: list[str] | None, col: int) -> str:
    return f"column {col} ({columns[col]!r})" if columns else f"column {col}"


def _column_names(metadata: dict[str, Any]) -> dict[str, list[str]]:
    """The column names of a dataset's arrays: its own, else its env's layout (if known)."""
    names: dict[str, list[str]] = {}
    layout = LAYOUTS.get(str(metadata.get("env")))
    if layout is not None:
        columns, s_cols, i_cols, l_cols, _ = layout
        names = {"inputs": list(columns[i_cols]), "labels": list(columns[l_cols]),
                 "states": list(columns[s_cols])}
    for key, meta in (("inputs", "input_names"), ("labels", "label_names")):
        if isinstance(metadata.get(meta), list):
            names[key] = [str(c) for c in metadata[meta]]
    return names


def check_trajectory_rows(source: str, trajectory_ids: np.ndarray) -> None:
    """A ValueError unless the file holds >= 2 rows and some trajectory has >= 2 rows.

    (A one-row trajectory is a start state without a step; single short ones are kept, as
    the segmentation of a subsampled file can make them, but data made only of them is
    refused.)
    """
    if trajectory_ids.shape[0] < 2:
        raise ValueError(f"{source}: holds {trajectory_ids.shape[0]} row(s); a dataset needs at "
                         "least 2 (a trajectory is a start state and a step)")
    _, counts = np.unique(trajectory_ids, return_counts=True)
    if counts.max() < 2:
        raise ValueError(f"{source}: every one of its {counts.size} trajectories has a single "
                         "row; a trajectory needs at least 2 (a start state and a step)")


def check_time_index(source: str, trajectory_ids: np.ndarray, time_index: np.ndarray) -> None:
    """A ValueError unless every row's step is ``>= 0`` and no step repeats in a trajectory.

    (The rows of a trajectory are put in time order by these steps: a repeated one would
    leave that order, and with it the test trajectory's reference controls, undefined.)
    """
    if time_index.size and int(time_index.min()) < 0:
        row = int(np.argmin(time_index))
        raise ValueError(f"{source}: time_index is {int(time_index[row])} at row {row}; steps "
                         "must be >= 0")
    order = np.lexsort((time_index, trajectory_ids))
    same = ((trajectory_ids[order][1:] == trajectory_ids[order][:-1])
            & (time_index[order][1:] == time_index[order][:-1]))
    if same.any():
        row = int(order[1:][same][0])
        raise ValueError(f"{source}: time_index {int(time_index[row])} appears twice in "
                         f"trajectory {int(trajectory_ids[row])} (row {row}); each step of a "
                         "trajectory must appear once")


def check_explore(value: object) -> float:
    """``explore`` as a float: a finite number ``>= 0``, else a ValueError.

    ``explore`` is the exploration noise of generated data, a fraction of the control bounds.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
        0.0 <= float(value) < float("inf")
    ):
        raise ValueError(f"explore must be a finite number >= 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class NormStats:
    """Per-feature mean and standard deviation used to normalise model inputs.

    The paper normalises the model input by the training set's mean and std (Appendix B.1);
    compute these once on the training split and apply them to every split and at test time.

    Attributes:
        mean: (d,) feature means.
        std: (d,) feature standard deviations (population, ddof = 0, like ``numpy.std``);
            features with zero spread get std 1 so that they are only centred.
    """

    mean: Tensor
    std: Tensor

    @classmethod
    def from_inputs(cls, inputs: Tensor) -> NormStats:
        """Statistics of inputs (N, d) over the rows."""
        if not isinstance(inputs, Tensor) or inputs.ndim != 2 or inputs.shape[0] < 1:
            raise ValueError(
                "inputs must be a tensor of shape (N, d) with N >= 1, received "
                f"{tuple(inputs.shape) if isinstance(inputs, Tensor) else type(inputs).__name__}"
            )
        mean = inputs.mean(0)
        std = inputs.std(0, correction=0)
        std = torch.where(std > 0, std, torch.ones_like(std))
        return cls(mean=mean, std=std)

    def normalize(self, z: Tensor) -> Tensor:
        """(z - mean) / std; z (..., d) -> (..., d)."""
        return (z - self.mean.to(z)) / self.std.to(z)

    def denormalize(self, z: Tensor) -> Tensor:
        """Inverse of :meth:`normalize`; z (..., d) -> (..., d)."""
        return z * self.std.to(z) + self.mean.to(z)


@dataclass(frozen=True)
class ReferenceTrajectory:
    """One expert trajectory used as the reference of a closed-loop test.

    Attributes:
        trajectory_id: its id in the dataset.
        x0: start state (n,).
        goal: its goal (goal_dim,), e.g. ``dst`` of the 2D robot.
        states: expert states (T, n).
        inputs: model inputs (T, d_in).
        labels: expert controls (T, q), the labels the closed-loop controls are compared with.
    """

    trajectory_id: int
    x0: Tensor
    goal: Tensor
    states: Tensor
    inputs: Tensor
    labels: Tensor


def _as_2d(name: str, value: object, rows: int | None) -> Tensor:
    if not isinstance(value, Tensor) or not value.is_floating_point() or value.ndim != 2:
        raise ValueError(
            f"{name} must be a floating-point tensor of shape (N, d), received "
            f"{tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__}"
        )
    if rows is not None and value.shape[0] != rows:
        raise ValueError(f"{name} must have {rows} rows (like inputs), received {value.shape[0]}")
    return value


@dataclass(frozen=True)
class TrajectoryDataset:
    """Rows of expert trajectories stacked one after another.

    Attributes:
        inputs: model inputs z, (N, d_in) (e.g. robot: px, py, θ, v, dst).
        labels: expert controls u, (N, q).
        states: simulator states x, (N, n), the state the HOCBF layer of a model uses.
        trajectory_ids: (N,) int64 id of the trajectory of each row.
        time_index: (N,) int64 step of each row within its trajectory.
        metadata: JSON-serialisable dict; always holds ``"env"`` (env name) and
            ``"goal_columns"`` (which input columns hold the goal), plus e.g. the env
            settings, the expert settings and the source.
        stats: normalisation statistics to use with this data (set by :meth:`with_stats`,
            e.g. the training split's on the validation split); ``None`` until set.
    """

    inputs: Tensor
    labels: Tensor
    states: Tensor
    trajectory_ids: Tensor
    time_index: Tensor
    metadata: dict[str, Any] = field(default_factory=dict)
    stats: NormStats | None = None

    def __post_init__(self) -> None:
        n = _as_2d("inputs", self.inputs, None).shape[0]
        _as_2d("labels", self.labels, n)
        _as_2d("states", self.states, n)
        for name in ("trajectory_ids", "time_index"):
            v = getattr(self, name)
            if not isinstance(v, Tensor) or v.dtype != torch.int64 or tuple(v.shape) != (n,):
                raise ValueError(
                    f"{name} must be an int64 tensor of shape ({n},), received "
                    f"{(v.dtype, tuple(v.shape)) if isinstance(v, Tensor) else type(v).__name__}"
                )
        if not isinstance(self.metadata, dict) or "env" not in self.metadata:
            raise ValueError(
                f"metadata must be a dict with an 'env' entry, received {self.metadata!r}"
            )
        cols = self.metadata.get("goal_columns", [])
        if any(not 0 <= int(c) < self.inputs.shape[1] for c in cols):
            raise ValueError(
                f"metadata['goal_columns'] {cols} out of range for {self.inputs.shape[1]} inputs"
            )

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return self.inputs.shape[0]

    @property
    def env(self) -> str:
        """Name of the env the data belongs to."""
        return str(self.metadata["env"])

    @property
    def goals(self) -> Tensor:
        """The goal part of every input row, (N, goal_dim)."""
        return self.inputs[:, list(self.metadata.get("goal_columns", []))]

    @property
    def trajectories(self) -> Tensor:
        """Sorted unique trajectory ids, (K,)."""
        return torch.unique(self.trajectory_ids)

    @property
    def num_trajectories(self) -> int:
        """K, the number of trajectories."""
        return int(self.trajectories.numel())

    def select(self, rows: Tensor) -> TrajectoryDataset:
        """A dataset of the given rows (bool mask (N,) or int64 indices), same metadata/stats."""
        return TrajectoryDataset(
            inputs=self.inputs[rows],
            labels=self.labels[rows],
            states=self.states[rows],
            trajectory_ids=self.trajectory_ids[rows],
            time_index=self.time_index[rows],
            metadata=dict(self.metadata),
            stats=self.stats,
        )

    def trajectory(self, trajectory_id: int) -> TrajectoryDataset:
        """The rows of one trajectory in time order."""
        mask = self.trajectory_ids == int(trajectory_id)
        if not bool(mask.any()):
            raise ValueError(
                f"trajectory_id {trajectory_id} not in the dataset (ids "
                f"{int(self.trajectories.min())}..{int(self.trajectories.max())})"
            )
        rows = torch.nonzero(mask).squeeze(-1)
        return self.select(rows[torch.argsort(self.time_index[rows])])

    def input_stats(self) -> NormStats:
        """Mean/std of this dataset's inputs (call it on the training split)."""
        return NormStats.from_inputs(self.inputs)

    def with_stats(self, stats: NormStats | None = None) -> TrajectoryDataset:
        """A copy carrying ``stats`` (default: this dataset's own input statistics)."""
        stats = self.input_stats() if stats is None else stats
        if not isinstance(stats, NormStats) or stats.mean.shape != (self.inputs.shape[1],):
            raise ValueError(
                f"stats must be NormStats over {self.inputs.shape[1]} input features, "
                f"received {stats!r}"
            )
        return TrajectoryDataset(
            self.inputs,
            self.labels,
            self.states,
            self.trajectory_ids,
            self.time_index,
            dict(self.metadata),
            stats,
        )

    def normalized_inputs(self) -> Tensor:
        """Inputs normalised by :attr:`stats` (which must be set), (N, d_in)."""
        if self.stats is None:
            raise ValueError("stats is None: call with_stats(train.input_stats()) first")
        return self.stats.normalize(self.inputs)

    # ------------------------------------------------------------- persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to a ``.npz`` file atomically (temp file, then ``os.replace``).

        Args:
            path: destination; ``.npz`` is appended when missing.

        Returns:
            The path written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        try:
            meta = json.dumps(self.metadata)
        except TypeError as err:
            raise ValueError(f"metadata must be JSON-serialisable: {err}") from err
        arrays = {
            "format": np.array(_FORMAT),
            "metadata": np.array(meta),
            "inputs": self.inputs.detach().cpu().numpy(),
            "labels": self.labels.detach().cpu().numpy(),
            "states": self.states.detach().cpu().numpy(),
            "trajectory_ids": self.trajectory_ids.cpu().numpy(),
            "time_index": self.time_index.cpu().numpy(),
        }
        if self.stats is not None:
            arrays["stats_mean"] = self.stats.mean.detach().cpu().numpy()
            arrays["stats_std"] = self.stats.std.detach().cpu().numpy()
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            mask = os.umask(0o022)  # mkstemp makes 0o600 files: give the usual mode
            os.umask(mask)
            os.fchmod(fd, 0o666 & ~mask)
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrajectoryDataset:
        """Read a dataset written by :meth:`save`.

        The arrays are checked as they are read: real, finite, at most 1e6 in magnitude
        (``MAX_MAGNITUDE``), the env's column counts (robot2d, manipulator), integer
        trajectory ids and steps, equal row counts and at least 2 rows; a fault is one
        ValueError naming the file, the array, the column and the first bad row.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no dataset file at {str(path)!r}")
        source = str(path)
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z.files or str(z["format"]) != _FORMAT:
                raise ValueError(
                    f"{str(path)!r} is not a TrajectoryDataset file (expected format "
                    f"{_FORMAT!r}, found {str(z['format']) if 'format' in z.files else None!r})"
                )
            missing = [k for k in ("metadata", "inputs", "labels", "states", "trajectory_ids",
                                   "time_index") if k not in z.files]
            if missing:
                raise ValueError(f"{source}: the dataset file has no {', '.join(missing)}")
            metadata = json.loads(str(z["metadata"]))
            if not isinstance(metadata, dict):
                raise ValueError(f"{source}: metadata must be a JSON object")
            names = _column_names(metadata)
            arrays = {key: check_values(source, key, z[key], names.get(key))
                      for key in ("inputs", "labels", "states")}
            rows = arrays["inputs"].shape[0]
            index = {}
            for key in ("trajectory_ids", "time_index"):
                value = z[key]
                if not np.issubdtype(value.dtype, np.integer) or value.shape != (rows,):
                    raise ValueError(f"{source}: {key} must be integers of shape ({rows},), "
                                     f"received {value.dtype} {value.shape}")
                index[key] = value.astype(np.int64, copy=False)
            for key in ("labels", "states"):
                if arrays[key].shape[0] != rows:
                    raise ValueError(f"{source}: {key} has {arrays[key].shape[0]} rows, inputs "
                                     f"{rows}")
            check_trajectory_rows(source, index["trajectory_ids"])
            check_time_index(source, index["trajectory_ids"], index["time_index"])
            stats = None
            if "stats_mean" in z.files:
                mean, std = (check_values(source, k, z[k].reshape(1, -1)).reshape(-1)
                             for k in ("stats_mean", "stats_std"))
                stats = NormStats(torch.from_numpy(mean), torch.from_numpy(std))
            return cls(
                inputs=torch.from_numpy(arrays["inputs"]),
                labels=torch.from_numpy(arrays["labels"]),
                states=torch.from_numpy(arrays["states"]),
                trajectory_ids=torch.from_numpy(index["trajectory_ids"]),
                time_index=torch.from_numpy(index["time_index"]),
                metadata=metadata,
                stats=stats,
            )


def select_test_trajectory(dataset: TrajectoryDataset, goal: object = None) -> ReferenceTrajectory:
    """Pick the reference trajectory of a closed-loop test.

    The authors evaluate a model from the standard initial state toward one destination and
    compare its controls with that trajectory's labels step by step. This returns the
    trajectory whose goal is nearest to ``goal`` (ties: the lowest id).

    Args:
        dataset: expert trajectories (``metadata["goal_columns"]`` must name the goal inputs).
        goal: requested goal, a float or (goal_dim,) sequence/tensor; default the mean goal
            of the dataset (for the 2D robot: dst ≈ 0, the head-on case).

    Returns:
        A :class:`ReferenceTrajectory`.
    """
    cols = list(dataset.metadata.get("goal_columns", []))
    if not cols:
        raise ValueError("dataset.metadata['goal_columns'] is empty: the goal inputs are unknown")
    first = dataset.select(dataset.time_index == dataset.time_index.min())
    goals = first.goals
    if goal is None:
        target = goals.mean(0)
    else:
        target = torch.as_tensor(goal, dtype=goals.dtype, device=goals.device).reshape(-1)
        if target.shape[0] != len(cols):
            raise ValueError(
                f"goal must have {len(cols)} entries (goal columns {cols}), received "
                f"{target.shape[0]}"
            )
    dist = torch.linalg.vector_norm(goals - target, dim=-1)
    best = int(first.trajectory_ids[int(torch.argmin(dist))])
    traj = dataset.trajectory(best)
    return ReferenceTrajectory(
        trajectory_id=best,
        x0=traj.states[0],
        goal=traj.goals[0],
        states=traj.states,
        inputs=traj.inputs,
        labels=traj.labels,
    )
