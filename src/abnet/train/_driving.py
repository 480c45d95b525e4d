"""``train_driving``: fit one vision model of the driving benchmark on NMPC episodes.

Training follows Appendix B.3 (Adam, learning rate 1e-3, MSE) on frame sequences: every batch
holds ``batch_size`` whole episodes, cut into chunks of ``chunk`` steps that are fed in time
order with the LSTM state carried from chunk to chunk and detached between them (truncated
back-propagation through time). Frames are rendered from the stored states when a chunk is
used. A checkpoint is written atomically after every epoch; a rerun with the same ``out``
resumes, and a finished run is returned as it is.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .._errors import CheckpointError, NonFiniteLossError
from ..data import DrivingDataset, generate_driving_dataset
from ._checkpoint import (
    CHECKPOINT_NAME,
    capture_rng,
    load_checkpoint,
    restore_rng,
    run_lock,
    save_checkpoint,
)
from ._driving_models import DRIVING_MODELS, DrivingModel, DrivingModelConfig, build_driving_model

__all__ = ["DrivingTrainResult", "load_driving_model", "train_driving"]

_FORMAT = "abnet.driving_model/1"


@dataclass
class DrivingTrainResult:
    """A trained driving model and its training record.

    Attributes:
        model: the :class:`DrivingModel` (eval mode).
        history: per-epoch ``{"epoch", "train_loss", "seconds"}``.
        seconds: total training wall time [s] over all (resumed) sessions.
        checkpoint: the checkpoint file.
        data: the dataset folder.
    """

    model: DrivingModel
    history: list[dict[str, float]]
    seconds: float
    checkpoint: Path
    data: Path


def _say(message: str, show: bool) -> None:
    if show:
        print(message, file=sys.stderr, flush=True)


def load_driving_model(path: str | os.PathLike[str]) -> tuple[DrivingModel, dict[str, Any]]:
    """Rebuild a driving model from its checkpoint (file or folder).

    Returns:
        The model in eval mode and the checkpoint payload (without the optimizer state).
    """
    payload = load_checkpoint(path)
    if payload.get("format") != _FORMAT:
        raise ValueError(f"{path} is not a driving-model checkpoint (format "
                         f"{payload.get('format')!r})")
    model = DrivingModel(DrivingModelConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    payload = {k: v for k, v in payload.items() if k not in ("optimizer", "state_dict")}
    return model, payload


def save_driving_model(model: DrivingModel, path: str | os.PathLike[str],
                       **metadata: Any) -> Path:
    """Write a finished (e.g. merged) model as a checkpoint :func:`load_driving_model` reads."""
    payload = {"format": _FORMAT, "config": model.config.to_dict(),
               "state_dict": model.state_dict(), "finished": True, **metadata}
    return save_checkpoint(payload, path)


def _sequences(data: DrivingDataset) -> tuple[torch.Tensor, int]:
    """``(E, T)`` frame indices of each episode (equal lengths) and ``T``."""
    lengths = torch.bincount(data.episode_of)
    t = int(lengths.min())
    rows = [torch.nonzero(data.episode_of == e).squeeze(1)[:t] for e in range(len(lengths))]
    return torch.stack(rows), t


def train_driving(
    model: str,
    *,
    out: str | os.PathLike[str],
    heads: int | None = None,
    data: str | os.PathLike[str] | None = None,
    episodes: int = 200,
    steps: int | None = None,
    epochs: int = 5,
    batch_size: int = 8,
    chunk: int = 10,
    lr: float = 1e-3,
    seed: int = 0,
    workers: int = 2,
    options: dict[str, Any] | None = None,
    progress: bool = True,
    resume: bool | None = None,
    overwrite: bool = False,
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
        epochs: passes over the episodes (the paper: 5).
        batch_size: episodes per batch.
        chunk: truncated-BPTT length [steps].
        lr: Adam learning rate (Appendix B.3: 1e-3).
        seed: seed of initialisation, shuffling and dropout.
        workers: data-generation processes.
        options: :class:`DrivingModelConfig` fields (``dropout``, ``aux``, ...).
        progress: tqdm bars and messages on stderr.
        resume: ``None`` continues a checkpoint in ``out`` of the same run (model, heads,
            epochs, batch size, chunk, lr, seed, options and the data by content) and
            refuses one of another run; ``True`` requires such a checkpoint; ``False``
            refuses any checkpoint in ``out``.
        overwrite: replace the checkpoint that ``resume`` would refuse by a fresh run.

    Returns:
        A :class:`DrivingTrainResult`.

    Raises:
        ValueError: for a bad setting, a checkpoint of another run in ``out`` (without
            ``overwrite``), or an ``out`` in use by another live run.
    """
    if model not in DRIVING_MODELS or not DRIVING_MODELS[model][2]:
        trainable = [k for k, v in DRIVING_MODELS.items() if v[2]]
        raise ValueError(f"model must be one of {', '.join(trainable)} (abnet-sc is merged, not "
                         f"trained), got {model!r}")
    for name, value in (("epochs", epochs), ("batch_size", batch_size), ("chunk", chunk)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: continue the run in out, "
                         "or replace it")
    out = Path(out)
    with run_lock(out):  # one writer per folder; also checks that out is a writable folder
        return _fit_driving(
            model, out, heads=heads, data=data, episodes=episodes, steps=steps, epochs=epochs,
            batch_size=batch_size, chunk=chunk, lr=lr, seed=seed, workers=workers,
            options=options, progress=progress, resume=resume, overwrite=overwrite,
        )


def _content_digest(dataset: DrivingDataset) -> str:
    """SHA-256 of the episodes' states, controls and scenarios (what training reads)."""
    digest = hashlib.sha256()

    def add(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            digest.update(f"{value.dtype}{tuple(value.shape)}".encode())
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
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


def _plan_changes(saved: Any, want: dict[str, Any], legacy_data: str) -> list[str]:
    """What differs between a checkpoint's plan and this run's (empty: the same run)."""
    if not isinstance(saved, dict):
        return ["the checkpoint records no training plan"]
    saved = dict(saved)
    if saved.get("data") == legacy_data:  # plans once recorded the data folder as typed
        saved["data"] = want["data"]
    changes = []
    for key in want:
        if saved.get(key) != want[key]:
            if key == "data":
                changes.append(f"the data differ (episode content sha256 "
                               f"{str(saved.get(key))[:12]} in the checkpoint, {want[key][:12]} "
                               "in this run)")
            else:
                changes.append(f"{key} is {saved.get(key)!r} in the checkpoint, {want[key]!r} "
                               "in this run")
    return changes


def _fit_driving(
    model: str, out: Path, *, heads: int | None, data: str | os.PathLike[str] | None,
    episodes: int, steps: int | None, epochs: int, batch_size: int, chunk: int, lr: float,
    seed: int, workers: int, options: dict[str, Any] | None, progress: bool,
    resume: bool | None, overwrite: bool,
) -> DrivingTrainResult:
    root = Path(data) if data is not None else out.parent / "data"
    if data is None:
        report = generate_driving_dataset(root, episodes=episodes, steps=steps, seed=seed,
                                          workers=workers, progress=progress)
        if report.generated:
            _say(f"generated {len(report.generated)} NMPC episodes in {root}", progress)
    try:
        dataset = DrivingDataset(root)
    except (RuntimeError, EOFError, KeyError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        raise ValueError(f"cannot read the driving episodes in {root}: an episode file is "
                         f"truncated or not one ({type(err).__name__})") from err
    seqs, length = _sequences(dataset)
    ckpt_path = out / CHECKPOINT_NAME

    torch.manual_seed(seed)
    net = build_driving_model(model, heads, **(options or {}))
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    history: list[dict[str, float]] = []
    seconds = 0.0
    start_epoch = 0
    want = {"model": model, "heads": net.members, "epochs": epochs, "batch_size": batch_size,
            "chunk": chunk, "lr": lr, "seed": seed, "data": _content_digest(dataset),
            "episodes": len(dataset.episode_ids), "options": dict(options or {})}
    if resume and not ckpt_path.is_file():
        raise FileNotFoundError(f"--resume: no {CHECKPOINT_NAME} in {out}")
    if ckpt_path.is_file() and resume is False and not overwrite:
        raise ValueError(f"{out} already holds a checkpoint ({CHECKPOINT_NAME}): continue that "
                         "run with --resume (resume=True), or replace it with --overwrite "
                         "(overwrite=True)")
    if ckpt_path.is_file() and resume is not False:
        try:
            payload = load_checkpoint(ckpt_path)
        except CheckpointError as err:
            if not overwrite:
                raise
            changes = [err.reason]
        else:
            if payload.get("format") != _FORMAT:
                changes = [f"not a driving-model checkpoint (format {payload.get('format')!r})"]
            else:
                changes = _plan_changes(payload.get("plan"), want, str(root))
        if changes and not overwrite:
            raise ValueError(f"{out} holds a checkpoint of another run (" + "; ".join(changes)
                             + "): resume with that run's settings, or replace it with "
                             "--overwrite (overwrite=True)")
        if changes:
            _say(f"replacing the checkpoint in {out} (" + "; ".join(changes) + ")", progress)
        else:
            net.load_state_dict(payload["state_dict"])
            optimizer.load_state_dict(payload["optimizer"])
            restore_rng(payload["rng"], generator)
            history = list(payload["history"])
            seconds = float(payload["seconds"])
            start_epoch = len(history)
            _say(f"resuming {model} in {out} after epoch {start_epoch}", progress and
                 start_epoch < epochs)
    bar = None
    if progress and start_epoch < epochs:
        from tqdm import tqdm

        n_batches = -(-seqs.shape[0] // batch_size) * -(-length // chunk)
        bar = tqdm(total=(epochs - start_epoch) * n_batches, desc=f"train {model}")
    for epoch in range(start_epoch, epochs):
        t0 = time.perf_counter()
        net.train()
        order = torch.randperm(seqs.shape[0], generator=generator)
        total, count = 0.0, 0
        for first in range(0, len(order), batch_size):
            episodes_idx = order[first:first + batch_size]
            rows = seqs[episodes_idx]  # (B, T) frame indices
            scenario = dataset.scenario.index(episodes_idx)
            state = None
            for t in range(0, length, chunk):
                idx = rows[:, t:t + chunk]
                b, c = idx.shape
                frames = dataset.render(idx.reshape(-1)).reshape(b, c, *dataset_frame_shape(
                    dataset))
                x = dataset.states[idx]
                u_star = dataset.controls[idx]
                output = net(frames, x, scenario, state)
                loss = net.loss(output, u_star)
                if not bool(torch.isfinite(loss)):
                    raise NonFiniteLossError("training loss", float(loss.detach()), epoch + 1)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                bad = next((float(p.detach().sum()) for p in net.parameters()
                            if not bool(torch.isfinite(p.detach().sum()))), None)
                if bad is not None:  # the next forward would fail inside the QP's input check
                    raise NonFiniteLossError("model parameters after the optimizer step", bad,
                                             epoch + 1)
                state = (output.state[0].detach(), output.state[1].detach())  # truncated BPTT
                total += float(loss.detach()) * b * c
                count += b * c
                if bar is not None:
                    bar.update()
                    bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        seconds += time.perf_counter() - t0
        history.append({"epoch": epoch + 1, "train_loss": total / max(count, 1),
                        "seconds": time.perf_counter() - t0})
        save_checkpoint({
            "format": _FORMAT, "config": net.config.to_dict(), "state_dict": net.state_dict(),
            "optimizer": optimizer.state_dict(), "rng": capture_rng(generator),
            "history": history, "seconds": seconds, "plan": want,
            "finished": epoch + 1 == epochs,
        }, ckpt_path)
    if bar is not None:
        bar.close()
    net.eval()
    return DrivingTrainResult(net, history, seconds, ckpt_path, root)


def dataset_frame_shape(dataset: DrivingDataset) -> tuple[int, int, int]:
    """``(3, H, W)`` of the dataset's frames."""
    return (3, dataset.camera.height, dataset.camera.width)
