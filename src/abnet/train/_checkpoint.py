"""Checkpoints: atomic writes, safe loading, run-folder locks and RNG state capture.

A checkpoint is a ``torch.save`` archive of tensors and plain Python data (dicts, lists,
tuples, strings, numbers, ``None``). It is read with ``torch.load(weights_only=True)``, so a
file that holds any other object (a pickled callable, for one) is refused without running
it. Every file is written to a temporary file in the destination folder, flushed to disk and
moved into place with ``os.replace``: a killed run leaves the previous file intact, and at
worst a ``.<name>.<random>.tmp`` file that the next run holding the folder removes.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pickle
import random
import re
import socket
import tempfile
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from .._errors import CheckpointError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "CHECKPOINT_NAME",
    "LOCK_NAME",
    "atomic_write",
    "atomic_write_text",
    "capture_rng",
    "clean_temp_files",
    "load_checkpoint",
    "restore_rng",
    "run_lock",
    "save_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.pt"
LOCK_NAME = ".abnet.lock"
# ".<name>.<8 characters of tempfile.mkstemp>.tmp", the temporary files of atomic_write
_TEMP_FILE = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP}
_HELD: dict[Path, int] = {}  # folders this process holds (run_lock is re-entrant)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(
    path: str | os.PathLike[str],
    write: Callable[[IO[bytes]], None],
    *,
    verify: Callable[[str], None] | None = None,
) -> Path:
    """Write a file atomically: temporary file, flush and fsync, then ``os.replace``.

    The file gets the usual mode (``0o666`` less the umask), not ``mkstemp``'s ``0o600``;
    on any failure the temporary file is removed and the destination is left as it was.

    Args:
        path: destination file (its folder is created).
        write: writes the content to the binary handle it is given.
        verify: called with the temporary file's path before it replaces ``path``; an
            exception it raises aborts the write.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        if verify is not None:
            verify(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write` of UTF-8 text."""
    data = text.encode()
    return atomic_write(path, lambda handle: handle.write(data))


def _resolve(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    if path.is_file():
        return path
    return path / CHECKPOINT_NAME if path.is_dir() or path.suffix == "" else path


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write ``payload`` with ``torch.save`` atomically (see :func:`atomic_write`).

    The written file is read back with :func:`load_checkpoint`'s safe loader before it
    replaces the destination, so a checkpoint that could not be loaded is never written.

    Args:
        payload: tensors and plain Python data (dicts, lists, tuples, strings, numbers,
            booleans, ``None``); no NumPy arrays or other objects.
        path: a file, or a folder (``checkpoint.pt`` inside it is written).

    Returns:
        The path of the written file.

    Raises:
        TypeError: when ``payload`` is not a dict or holds other objects.
        OSError: when the file cannot be written (e.g. the disk is full).
    """
    if not isinstance(payload, dict):
        raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
    target = Path(path)
    if target.is_dir() or target.suffix == "":
        target = target / CHECKPOINT_NAME

    def write(handle: IO[bytes]) -> None:
        try:
            torch.save(payload, handle)
        except RuntimeError as err:  # torch reports failed writes (a full disk) this way
            raise OSError(f"cannot write the checkpoint {target}: {_first_line(err)}") from err

    def verify(tmp: str) -> None:
        try:
            _read(tmp, target)
        except CheckpointError as err:
            raise TypeError("payload cannot be stored as a checkpoint: "
                            f"{err.reason.split(';')[0]}") from err

    return atomic_write(target, write, verify=verify)


def _first_line(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    cut = text.find(". ")
    text = text[:cut + 1] if 0 < cut < limit else text
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _legacy_numpy() -> list[Any]:
    """The NumPy objects of checkpoints that stored NumPy's RNG state as an array."""
    try:
        from numpy.core.multiarray import _reconstruct
    except ImportError:  # pragma: no cover - NumPy 2 without the numpy.core alias
        from numpy._core.multiarray import _reconstruct
    return [_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def _read(file: str | os.PathLike[str], shown: object) -> dict[str, Any]:
    try:
        with torch.serialization.safe_globals(_legacy_numpy()), warnings.catch_warnings():
            # a plain pickle file warns about its protocol before it is refused
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            payload = torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        text = str(err)
        found = (re.search(r"Unsupported global: GLOBAL (\S+)", text)
                 or re.search(r"Can only build .* but got <class '([^']+)'>", text))
        if found:
            reason = (f"it holds an object of {found.group(1)}, and a checkpoint may hold only "
                      "tensors and plain data; it was not loaded (unpickling it could run code)")
        else:
            reason = "it is not a checkpoint, or it is corrupt"
        raise CheckpointError(shown, reason) from err
    except (RuntimeError, EOFError, KeyError, ValueError, IndexError, TypeError,
            AttributeError, zipfile.BadZipFile) as err:
        raise CheckpointError(shown, "it is empty, truncated or not a checkpoint "
                              f"({type(err).__name__}: {_first_line(err)})") from err
    if not isinstance(payload, dict):
        raise CheckpointError(shown, f"it holds a {type(payload).__name__}, not a checkpoint "
                              "dictionary")
    return payload


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (a file or its folder).

    The file is loaded with ``torch.load(weights_only=True)``: nothing in it is executed.

    Raises:
        FileNotFoundError: when there is no checkpoint at ``path``.
        abnet.CheckpointError: (a ``ValueError``) when the file is empty, truncated, not a
            checkpoint, or holds objects other than tensors and plain data.
    """
    target = _resolve(path)
    if not target.is_file():
        raise FileNotFoundError(f"no checkpoint at {target}")
    return _read(target, target)


def capture_rng(generator: torch.Generator | None = None) -> dict[str, Any]:
    """Snapshot the Python, NumPy and torch (CPU, CUDA) random states and ``generator``.

    Every entry is a tensor or plain data, so the snapshot loads with ``weights_only=True``.
    """
    name, key, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {"bit_generator": str(name), "key": torch.from_numpy(key.astype(np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    if generator is not None:
        state["generator"] = generator.get_state()
    return state


def restore_rng(state: dict[str, Any], generator: torch.Generator | None = None) -> None:
    """Restore states captured by :func:`capture_rng` (or by its former NumPy-tuple form)."""
    random.setstate(state["python"])
    saved = state["numpy"]
    if isinstance(saved, dict):
        saved = (saved["bit_generator"], saved["key"].numpy().astype(np.uint32), saved["pos"],
                 saved["has_gauss"], saved["cached_gaussian"])
    np.random.set_state(saved)
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if generator is not None and "generator" in state:
        generator.set_state(state["generator"])


def clean_temp_files(folder: str | os.PathLike[str]) -> list[str]:
    """Remove the temporary files that killed :func:`atomic_write` calls left in ``folder``.

    Call it only while holding the folder (:func:`run_lock`): a temporary file of a live
    writer would be removed as well.

    Returns:
        The names of the removed files.
    """
    removed = []
    with os.scandir(folder) as entries:
        for entry in entries:
            if _TEMP_FILE.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)
                    removed.append(entry.name)
    return removed


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 4096).decode())
        return f"pid {info['pid']} on {info['host']}, since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "its lock file holds no readable owner"


def _acquire(lock: Path) -> int | None:
    """The locked descriptor of ``lock``; ``None`` where the file system has no locks."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise ValueError(
                f"{lock.parent} is in use by another abnet run ({holder}); wait for it to "
                "finish, or write to another folder"
            ) from None
        except OSError as err:
            os.close(fd)
            if err.errno not in _NO_LOCKS:
                raise
            warnings.warn(f"the file system of {lock.parent} offers no file locks "
                          f"({err.strerror}): running without the one-writer check",
                          RuntimeWarning, stacklevel=4)
            return None
        except BaseException:
            os.close(fd)
            raise
        # The previous holder removes the file as it lets go: lock the file now at the path.
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                             "since": since}).encode())
    return fd


@contextlib.contextmanager
def run_lock(folder: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold ``folder`` as the only abnet run writing into it.

    Creates the folder, takes an exclusive ``flock`` on its ``.abnet.lock`` file (holding the
    pid and host of this process) and removes the temporary files of killed writes. The
    operating system releases the lock when the process ends, however it ends, so a lock
    file left by a killed run never blocks the next one. Re-entrant within a process.

    Raises:
        ValueError: when another process holds the folder, or ``folder`` is a file.
        OSError: when the folder cannot be created or written (e.g. ``PermissionError``).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"the run folder {folder} is a file, not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    key = folder.resolve()
    if key in _HELD or fcntl is None:
        _HELD[key] = _HELD.get(key, 0) + 1
        try:
            yield folder
        finally:
            _HELD[key] -= 1
            if not _HELD[key]:
                del _HELD[key]
        return
    lock = folder / LOCK_NAME
    fd = _acquire(lock)
    _HELD[key] = 1
    try:
        if fd is not None:  # without a lock, a temporary file may be a live writer's
            clean_temp_files(folder)
        yield folder
    finally:
        del _HELD[key]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
        if fd is not None:
            os.close(fd)
