"""Atomic checkpoints and random-number-generator state capture for exact resumption."""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["CHECKPOINT_NAME", "capture_rng", "load_checkpoint", "restore_rng", "save_checkpoint"]

CHECKPOINT_NAME = "checkpoint.pt"


def _resolve(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    return path / CHECKPOINT_NAME if path.is_dir() or path.suffix == "" else path


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write ``payload`` with ``torch.save`` atomically.

    The data goes to a temporary file in the destination folder, is flushed to disk, and
    then replaces the destination with ``os.replace``; a run killed mid-write leaves the
    previous checkpoint intact.

    Args:
        payload: picklable dictionary (tensors, numbers, strings, nested dicts).
        path: a file, or a folder (``checkpoint.pt`` inside it is written).

    Returns:
        The path of the written file.
    """
    if not isinstance(payload, dict):
        raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
    target = _resolve(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return target


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (a file or its folder).

    Raises:
        FileNotFoundError: when there is no checkpoint at ``path``.
    """
    target = _resolve(path)
    if not target.is_file():
        raise FileNotFoundError(f"no checkpoint at {target}")
    # weights_only=False: the payload holds numpy RNG state and Python config objects.
    return torch.load(target, map_location="cpu", weights_only=False)


def capture_rng(generator: torch.Generator | None = None) -> dict[str, Any]:
    """Snapshot the Python, NumPy and torch (CPU, CUDA) random states and ``generator``."""
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    if generator is not None:
        state["generator"] = generator.get_state()
    return state


def restore_rng(state: dict[str, Any], generator: torch.Generator | None = None) -> None:
    """Restore states captured by :func:`capture_rng`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if generator is not None and "generator" in state:
        generator.set_state(state["generator"])
