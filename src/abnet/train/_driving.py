"""``train_driving``: fit one vision model of the driving benchmark on NMPC episodes.

Training follows Appendix B.3 and the authors' driving code (Adam, learning rate 1e-3, MSE, 5
epochs) on frame windows: every batch holds ``batch_size`` windows of ``seq_len`` consecutive
frames drawn at random from all training episodes, the LSTM starting from zero at each window.
Each epoch cuts every episode into ``ceil(T / seq_len)`` windows at a random phase, so it
covers every frame at least once. A held-out share of the episodes (``val_fraction``, by
episode) gives the validation loss of each epoch, computed in eval mode (test-time controls).
Frames come from the dataset's ``uint8`` cache. A checkpoint is written atomically after every
epoch; a rerun with the same ``out`` resumes, and a finished run is returned as it is. Under
``torchrun`` (``WORLD_SIZE > 1``) it trains data parallel (gloo, ``DistributedDataParallel``):
each batch's windows are split across the ranks and rank 0 writes the checkpoint.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import sys
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor

from ..checkpoint import run_lock
from ..data import DrivingDataset
from ..data._driving import DEFAULT_CACHE_BYTES
from ..envs.driving import driving_lower_floor
from ..models._vision import (
    _LEARNED_PENALTIES,
    KIND_LOSS_SCALE,
    DrivingModel,
    DrivingModelConfig,
    check_driving_options,
)
from ..tasks import DRIVING, DrivingTask
from ._logs import require_tensorboard
from ._loop import (
    TrainConfig,
    _distributed,
    fit,
    hash_tensor,
)

__all__ = ["DrivingTrainResult", "Windows", "held_out_r2", "held_out_targets",
           "train_driving"]


@dataclass
class DrivingTrainResult:
    """A trained driving model and its training record.

    Attributes:
        model: the :class:`DrivingModel` (eval mode).
        history: per-epoch ``{"epoch", "train_loss", "val_loss", "seconds", "lr"}``
            (``val_loss`` is ``None`` without validation episodes).
        seconds: total training wall time [s] over all (resumed) sessions.
        checkpoint: the checkpoint file.
        data: the dataset folder.
        val_episodes: file indices of the held-out validation episodes.
        dropped: ``{file index: reason}`` of the failed expert episodes left out.
        world_size: number of data-parallel processes.
        ranks_agree: under ``torchrun``, whether every rank ended with identical parameters.
    """

    model: DrivingModel
    history: list[dict[str, float]]
    seconds: float
    checkpoint: Path
    data: Path
    val_episodes: tuple[int, ...] = ()
    dropped: dict[int, str] | None = None
    world_size: int = 1
    ranks_agree: bool | None = None


def _say(message: str, show: bool) -> None:
    if show:
        print(message, file=sys.stderr, flush=True)


@torch.no_grad()
def held_out_targets(model: DrivingModel, data: str | os.PathLike[str] | DrivingDataset,
                     episodes: Any) -> tuple[Tensor, Tensor, Tensor | None]:
    """A ``"targets"`` model's fused desired speed and steering angle on whole episodes.

    Each episode runs as one sequence from a zero LSTM state, in eval mode, on the expert's
    frames and states; the members' targets are fused (the ABNets' by their fusion weights,
    the other models' by their mean).

    Args:
        model: a driving model with ``formulation="targets"``.
        data: the episode folder (or its :class:`~abnet.data.DrivingDataset`).
        episodes: episode ids (``DrivingDataset.episode_ids`` entries), e.g. a checkpoint's
            ``val_episodes``.

    Returns:
        ``(targets (F, 2), labels (F, 2), top (h, F, J) or None)`` over the ``F`` frames of
        the episodes: the fused ``(v*, δ*)``, the model's training labels
        (``config.labels``) and, for the BarrierNet models, every head's top-order penalties.
    """
    if model.config.formulation != "targets":
        raise ValueError(f"held-out targets need a model with formulation='targets', got "
                         f"{model.config.formulation!r}")
    dataset = data if isinstance(data, DrivingDataset) else DrivingDataset(data)
    ids = [int(e) for e in episodes]
    unknown = sorted(set(ids) - set(dataset.episode_ids))
    if not ids or unknown:
        where = "the dataset" if isinstance(data, DrivingDataset) else str(data)
        raise ValueError(f"episodes must name episodes of {where}, got "
                         f"{'none' if not ids else f'unknown ids {unknown[:5]}'}")
    labels = dataset.targets(model.config.labels)
    was_training = model.training
    model.eval()
    preds, truth, tops = [], [], []
    with torch.random.fork_rng(devices=[]):  # MC-dropout masks: the same on every call
        torch.manual_seed(0)
        try:
            for episode in ids:
                rows = torch.nonzero(dataset.episode_of == dataset.episode_ids.index(episode))[:, 0]
                scenario = dataset.scenario.index(dataset.episode_of[rows[:1]])
                out = model(dataset.render(rows)[None], dataset.states[rows][None], scenario)
                assert out.targets is not None
                fused = model.policy.fused_goal(out)
                preds.append(fused[0].double())
                truth.append(labels[rows].double())
                if out.info is not None:
                    tops.append(out.info.top.double())
        finally:
            model.train(was_training)
    return torch.cat(preds), torch.cat(truth), torch.cat(tops, 1) if tops else None


def r2_score(pred: Tensor, true: Tensor) -> Tensor:
    """``1 - SSE / SST`` per column of ``(F, k)`` predictions against their labels."""
    sse = (pred - true).square().sum(0)
    return 1 - sse / (true - true.mean(0)).square().sum(0)


def held_out_r2(model: DrivingModel, data: str | os.PathLike[str] | DrivingDataset,
                episodes: Any) -> dict[str, float]:
    """Held-out R² of a ``"targets"`` model's desired speed and steering angle.

    The targets of :func:`held_out_targets` against the model's training labels;
    ``R² = 1 - SSE / SST`` over all frames of the episodes.

    Args:
        model: a driving model with ``formulation="targets"``.
        data: the episode folder (or its :class:`~abnet.data.DrivingDataset`).
        episodes: episode ids, e.g. a checkpoint's ``val_episodes``.

    Returns:
        ``{"v": R² of v*, "delta": R² of δ*, "frames": number of frames}``.
    """
    pred, true, _ = held_out_targets(model, data, episodes)
    r2 = r2_score(pred, true).tolist()
    return {"v": r2[0], "delta": r2[1], "frames": int(true.shape[0])}


def split_episodes(count: int, fraction: float) -> tuple[Tensor, Tensor]:
    """Training and validation episode positions: a fixed draw, the same for every model.

    ``round(fraction * count)`` episodes (at least one when ``fraction > 0`` and there are two
    or more) are held out, chosen by a permutation of seed 0 so that every model and training
    seed of a dataset is validated on the same episodes.

    Args:
        count: number of episodes.
        fraction: share held out, in ``[0, 1)``.

    Returns:
        Sorted ``(train, valid)`` positions, ``(E_t,)`` and ``(E_v,)``.
    """
    n_val = round(fraction * count)
    if fraction > 0 and count >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, count - 1)
    order = torch.randperm(count, generator=torch.Generator().manual_seed(0))
    return order[n_val:].sort().values, order[:n_val].sort().values


def episode_windows(
    starts: Tensor, lengths: Tensor, seq_len: int, generator: torch.Generator | None = None
) -> Tensor:
    """Frame indices ``(N, seq_len)`` of windows that cover every frame of the episodes.

    Episode ``e`` (frames ``starts[e] ... starts[e] + lengths[e] - 1``) gives
    ``n = ceil(T / L)`` windows of ``L = seq_len`` frames starting at ``k L - o`` clamped to
    ``[0, T - L]``, ``k = 0 ... n - 1``; the phase ``o`` is drawn from ``[0, n L - T]`` with
    ``generator`` (``0`` without one: windows from the episode start). Windows in episode order.

    Args:
        starts: ``(E,)`` index of each episode's first frame.
        lengths: ``(E,)`` frames of each episode, each ``>= seq_len``.
        seq_len: window length ``L``.
        generator: draws the phases; ``None`` for the fixed tiling.
    """
    rows = []
    for first, t in zip(starts.tolist(), lengths.tolist(), strict=True):
        n = -(-t // seq_len)
        slack = n * seq_len - t
        phase = 0 if generator is None or slack == 0 else int(
            torch.randint(0, slack + 1, (), generator=generator))
        offsets = (torch.arange(n) * seq_len - phase).clamp(0, t - seq_len)
        rows.append(first + offsets[:, None] + torch.arange(seq_len))
    return torch.cat(rows) if rows else torch.empty(0, seq_len, dtype=torch.long)


class Windows:
    """Frame windows of a driving dataset as training data of :func:`abnet.train.fit`.

    A batch is ``(windows, seq_len)`` frame indices; its inputs are the frames, true states,
    scenarios, expert controls and labels ``(v, delta)`` of those frames.

    Args:
        dataset: the episodes.
        episodes: positions of the episodes used (training or validation).
        seq_len: frames per window.
        batch_size: windows per validation pass (training batches are the loop's).
        labels: ``(F, 2)`` label of every frame of the dataset.
        content: the dataset's content digest (``_content_digest``, computed once for the
            training and the validation windows).
    """

    def __init__(self, dataset: DrivingDataset, episodes: Tensor, seq_len: int,
                 batch_size: int, labels: Tensor, content: str) -> None:
        lengths = torch.bincount(dataset.episode_of)
        starts = torch.cumsum(lengths, 0) - lengths
        self.dataset, self.labels = dataset, labels
        self.starts, self.lengths = starts[episodes], lengths[episodes]
        self.episodes, self.seq_len, self.batch_size = episodes, seq_len, batch_size
        self.content = content
        self.fixed = episode_windows(self.starts, self.lengths, seq_len)

    def __len__(self) -> int:
        return self.fixed.shape[0]

    def batches(self, batch_size: int, generator: torch.Generator) -> Sequence[Tensor]:
        """Windows at a random phase per episode (:func:`episode_windows`), shuffled."""
        windows = episode_windows(self.starts, self.lengths, self.seq_len, generator)
        return windows[torch.randperm(windows.shape[0], generator=generator)].split(batch_size)

    def inputs(self, rows: Tensor) -> tuple[Tensor, Tensor, Any, Tensor, Tensor]:
        """Frames ``(W, L, 3, H, W')``, states, scenarios, expert controls and labels."""
        data = self.dataset
        frames = data.render(rows.reshape(-1)).reshape(*rows.shape, *data.frame_shape)
        scenario = data.scenario.index(data.episode_of[rows[:, 0]])
        return frames, data.states[rows], scenario, data.controls[rows], self.labels[rows]

    @torch.no_grad()
    def validation_loss(self, model: Any, chunk: int) -> float | None:
        """Mean training-loss value over the windows from the episode starts (``None``: none).

        The windows are taken ``batch_size`` at a time (``chunk`` is the robots' row count).
        """
        if len(self) == 0:
            return None
        total, count = 0.0, 0
        for rows in self.fixed.split(self.batch_size):
            total += float(model.training_loss(*self.inputs(rows))) * rows.numel()
            count += rows.numel()
        return total / count

    def finalize(self, model: Any) -> dict[str, Any]:
        """Nothing to do after training (ABNet-sc is a merge, :func:`merge_driving`)."""
        model.mark_finalized()
        return {}

    def digest(self) -> str:
        """SHA-256 of the episodes' content and of which episodes these windows use."""
        return hashlib.sha256((self.content + str(self.episodes.tolist())).encode()).hexdigest()


def train_driving(
    model: str,
    *,
    out: str | os.PathLike[str],
    heads: int | None = None,
    data: str | os.PathLike[str] | None = None,
    episodes: int = 200,
    steps: int | None = None,
    epochs: int = 5,
    batch_size: int = 4,
    seq_len: int = 32,
    val_fraction: float = 0.1,
    lr: float = 1e-3,
    seed: int = 0,
    workers: int = 2,
    options: dict[str, Any] | None = None,
    cache_bytes: int = DEFAULT_CACHE_BYTES,
    progress: bool = True,
    resume: bool | None = None,
    overwrite: bool = False,
    task: DrivingTask = DRIVING,
    tensorboard: bool = False,
) -> DrivingTrainResult:
    """Train one driving model (``abnet train driving --model KIND``).

    Args:
        model: a trainable kind of :data:`DRIVING_MODELS` (all but ``abnet-sc``, which is
            :func:`merge_driving` of a trained ``abnet`` and ``abnet-att``).
        out: checkpoint folder (``checkpoint.pt`` inside).
        heads: heads / ensemble members / dropout samples (default: the registry's).
        data: episode folder of :func:`abnet.data.generate_driving_dataset`; when ``None`` it
            is ``out/../data`` and is generated (or completed) there first.
        episodes: episodes generated when ``data`` is ``None``.
        steps: steps per generated episode (default: the env's 100).
        epochs: passes over the training frames (the paper: 5).
        batch_size: windows per batch (global, split across ranks under ``torchrun``). The
            authors use 64 windows of 32 frames on a GPU; 4 gives a 200-episode dataset
            about 180 optimiser steps per epoch on 2 CPU cores (16 windows: 45), and the
            models learn in steps, not frames, at this data size.
        seq_len: frames per window (the authors' 32); the shortest episode if shorter.
        val_fraction: share of the episodes held out for the validation loss, in ``[0, 1)``.
        lr: Adam learning rate (Appendix B.3: 1e-3).
        seed: seed of initialisation, window draws and dropout.
        workers: data-generation processes.
        options: :class:`DrivingModelConfig` fields (``dropout``, ``aux``, ...).
        cache_bytes: memory bound of the dataset's ``uint8`` frame cache [bytes].
        progress: tqdm bars and messages on stderr (rank 0).
        resume: ``None`` continues a checkpoint in ``out`` of the same run (model, heads,
            epochs, batch size, window length, validation share, lr, seed, options and the
            data by content) and refuses one of another run; ``True`` requires such a
            checkpoint; ``False`` refuses any checkpoint in ``out``.
        overwrite: replace the checkpoint that ``resume`` would refuse by a fresh run.
        task: the :class:`abnet.tasks.DrivingTask` whose data generator, dataset reader and
            model builder are used.
        tensorboard: also write TensorBoard events into ``out/tensorboard`` (needs
            ``pip install 'abnet[logs]'``). With or without it, ``out`` gets the training
            logs ``metrics.csv`` and ``loss.png`` (see :func:`abnet.train.fit`'s ``logs``).

    Returns:
        A :class:`DrivingTrainResult`.

    Raises:
        ValueError: for a bad setting, a checkpoint of another run in ``out`` (without
            ``overwrite``), or an ``out`` in use by another live run.
        ImportError: for ``tensorboard=True`` without the ``tensorboard`` package.
    """
    if not isinstance(task, DrivingTask):
        raise TypeError(f"task must be an abnet.tasks.DrivingTask, got {type(task).__name__}")
    if model not in task.models or not task.models[model][2]:
        trainable = [k for k, v in task.models.items() if v[2]]
        raise ValueError(f"model must be one of {', '.join(trainable)} (abnet-sc is merged, not "
                         f"trained), got {model!r}")
    for name, value in (("epochs", epochs), ("batch_size", batch_size), ("seq_len", seq_len)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if isinstance(val_fraction, bool) or not isinstance(val_fraction, (int, float)) or not (
        0 <= val_fraction < 1
    ):
        raise ValueError(f"val_fraction must be a number in [0, 1), got {val_fraction!r}")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: continue the run in out, "
                         "or replace it")
    options = check_driving_options(model, options)  # before any data is generated
    if tensorboard:
        require_tensorboard()  # before any data is generated
    out = Path(out)
    rank, _ = _distributed()
    # one writer per folder (rank 0 under torchrun); also checks that out is a writable folder
    with run_lock(out) if rank == 0 else contextlib.nullcontext(out):
        return _fit_driving(
            model, out, heads=heads, data=data, episodes=episodes, steps=steps, epochs=epochs,
            batch_size=batch_size, seq_len=seq_len, val_fraction=float(val_fraction), lr=lr,
            seed=seed, workers=workers, options=options, cache_bytes=cache_bytes,
            progress=progress, resume=resume, overwrite=overwrite, task=task,
            tensorboard=tensorboard,
        )


def _content_digest(dataset: DrivingDataset) -> str:
    """SHA-256 of the episodes' states, controls and scenarios (what training reads)."""
    digest = hashlib.sha256()

    def add(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            hash_tensor(digest, value)
        elif isinstance(value, dict):
            for key in sorted(value, key=str):
                digest.update(str(key).encode())
                add(value[key])
        elif isinstance(value, (list, tuple)):
            digest.update(f"{type(value).__name__}{len(value)}".encode())
            for item in value:
                add(item)
        else:
            digest.update(repr(value).encode())

    add([dataset.episode_ids, dataset.states, dataset.controls,
         [r.get("scenario") for r in dataset._records]])
    return digest.hexdigest()


def _fit_driving(
    model: str, out: Path, *, heads: int | None, data: str | os.PathLike[str] | None,
    episodes: int, steps: int | None, epochs: int, batch_size: int, seq_len: int,
    val_fraction: float, lr: float, seed: int, workers: int, options: dict[str, Any] | None,
    cache_bytes: int, progress: bool, resume: bool | None, overwrite: bool, task: DrivingTask,
    tensorboard: bool = False,
) -> DrivingTrainResult:
    rank, world = _distributed()
    show = progress and rank == 0
    root = Path(data) if data is not None else out.parent / "data"
    if data is None:
        if rank == 0:
            report = task.generate(root, episodes=episodes, steps=steps, seed=seed,
                                   workers=workers, progress=show)
            if report.generated:
                _say(f"generated {len(report.generated)} NMPC episodes in {root}", show)
        if world > 1:
            dist.barrier()
    try:
        dataset = task.dataset(root, cache_bytes=cache_bytes)
    except (RuntimeError, EOFError, KeyError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        raise ValueError(f"cannot read the driving episodes in {root}: an episode file is "
                         f"truncated or not one ({type(err).__name__})") from err
    if dataset.dropped:
        _say(f"left out {len(dataset.dropped)} failed NMPC episodes: " + "; ".join(
            f"{i}: {why}" for i, why in sorted(dataset.dropped.items())), show)
    lengths = torch.bincount(dataset.episode_of)
    seq_len = min(seq_len, int(lengths.min()))
    train_eps, val_eps = split_episodes(len(lengths), val_fraction)

    torch.manual_seed(seed)
    settings = dict(options or {})
    probe = DrivingModelConfig(kind=model, members=1, **{
        k: v for k, v in settings.items() if k in ("formulation", "labels")})
    labels = dataset.targets(probe.labels)  # (F, 2) label (v, delta) of every frame
    train_rows = torch.isin(dataset.episode_of, train_eps)  # (F,) the training frames
    if probe.formulation == "targets" and "target_loc" not in settings:
        # the targets head starts at the training labels' mean and spread
        y = labels[train_rows].double()
        settings["target_loc"] = tuple(float(v) for v in y.mean(0))
        settings.setdefault("target_scale", tuple(float(v) for v in y.std(0).clamp_min(1e-6)))
    if "lower_floor" not in settings and model in _LEARNED_PENALTIES:
        # the HOCBF admits every training frame of the expert, not only the initial states
        # (see driving_lower_floor): otherwise the QP brakes against the demonstrations near
        # the obstacle (339 of the 6,000 --quick frames lay outside C_1 at p_1 ≈ 3.4)
        settings["lower_floor"] = driving_lower_floor(
            lane_margin=settings.get("lane_margin", DrivingModelConfig.lane_margin),
            states=dataset.states[train_rows],
            scenario=dataset.scenario.index(dataset.episode_of[train_rows]))
    if "loss_scale" not in settings and model in KIND_LOSS_SCALE:
        settings["loss_scale"] = KIND_LOSS_SCALE[model]
    if settings.get("loss_scale") == "std":
        # every quantity's error in units of its spread over the training frames
        spread = torch.cat((labels[train_rows], dataset.controls[train_rows]), 1).double().std(0)
        settings["loss_scale"] = tuple(float(v) for v in spread.clamp_min(1e-6))
    net = task.build_model(model, heads, **settings)
    net.to(memory_format=torch.channels_last)  # conv weights in the inputs' memory order
    val_ids = tuple(dataset.episode_ids[i] for i in val_eps.tolist())
    config = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                         progress=progress)
    content = _content_digest(dataset)
    res = fit(net, Windows(dataset, train_eps, seq_len, batch_size, labels, content),
              Windows(dataset, val_eps, seq_len, batch_size, labels, content), config=config,
              out=out,
              resume=resume, overwrite=overwrite,
              run={"seq_len": seq_len, "val_fraction": val_fraction,
                   "episodes": len(dataset.episode_ids), "options": dict(options or {})},
              metadata={"task": "driving", "data_source": str(root),
                        "val_episodes": list(val_ids),
                        "dropped": {str(k): v for k, v in dataset.dropped.items()}},
              tensorboard=tensorboard)
    assert res.checkpoint is not None
    return DrivingTrainResult(net, res.history, sum(h["seconds"] for h in res.history),
                              res.checkpoint, root, val_ids, dict(dataset.dropped),
                              res.world_size, res.ranks_agree)
