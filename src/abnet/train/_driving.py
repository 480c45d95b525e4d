"""``train_driving``: fit one vision model of the driving benchmark on NMPC episodes.

Training follows Appendix B.3 (Adam, learning rate 1e-3, MSE) on frame sequences: every batch
holds ``batch_size`` whole episodes, cut into chunks of ``chunk`` steps that are fed in time
order with the LSTM state carried from chunk to chunk and detached between them (truncated
back-propagation through time). Frames are rendered from the stored states when a chunk is
used. A checkpoint is written atomically after every epoch; a rerun with the same ``out``
resumes, and a finished run is returned as it is.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..data import DrivingDataset, generate_driving_dataset
from ._checkpoint import CHECKPOINT_NAME, capture_rng, load_checkpoint, restore_rng, save_checkpoint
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

    Returns:
        A :class:`DrivingTrainResult`.
    """
    if model not in DRIVING_MODELS or not DRIVING_MODELS[model][2]:
        trainable = [k for k, v in DRIVING_MODELS.items() if v[2]]
        raise ValueError(f"model must be one of {', '.join(trainable)} (abnet-sc is merged, not "
                         f"trained), got {model!r}")
    for name, value in (("epochs", epochs), ("batch_size", batch_size), ("chunk", chunk)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    root = Path(data) if data is not None else out.parent / "data"
    if data is None:
        report = generate_driving_dataset(root, episodes=episodes, steps=steps, seed=seed,
                                          workers=workers, progress=progress)
        if report.generated:
            _say(f"generated {len(report.generated)} NMPC episodes in {root}", progress)
    dataset = DrivingDataset(root)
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
            "chunk": chunk, "lr": lr, "seed": seed, "data": str(root),
            "episodes": len(dataset.episode_ids), "options": dict(options or {})}
    if ckpt_path.is_file():
        payload = load_checkpoint(ckpt_path)
        if payload.get("format") == _FORMAT and payload.get("plan") == want:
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
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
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
