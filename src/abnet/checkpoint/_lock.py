"""Run-folder locks: one abnet run writes into a folder at a time."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import socket
import stat
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

from ._folders import check_output_folder

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "clean_temp_files", "run_lock"]

LOCK_NAME = ".abnet.lock"
# ".<name>.<8 characters of tempfile.mkstemp>.tmp", the temporary files of atomic_write
_TEMP_FILE = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP}
_HELD: dict[Path, int] = {}  # folders this process holds (run_lock is re-entrant)
# never follow a link planted as the lock, never block on a FIFO, never truncate at open
_OPEN_FLAGS = (os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
               | getattr(os, "O_NONBLOCK", 0))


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


def _not_a_lock(lock: Path, what: str) -> ValueError:
    return ValueError(f"the lock file {lock} {what}: abnet does not write through it; remove "
                      "it, or write to a folder only you can write")


def _open_lock(lock: Path) -> int:
    """Open (or create, mode 0600) ``lock`` without following a link; refuse anything else.

    The lock must be a regular file of this user with one link: a symbolic or hard link, a
    FIFO or another user's file planted under the name in a shared folder is never written.
    """
    try:
        fd = os.open(lock, _OPEN_FLAGS, 0o600)
    except OSError as err:
        if os.path.islink(lock):  # ELOOP (Linux) or EMLINK (FreeBSD) from O_NOFOLLOW
            raise _not_a_lock(lock, "is a symbolic link") from None
        if err.errno in (errno.EACCES, errno.EPERM) and os.path.lexists(lock):
            raise _not_a_lock(lock, "belongs to someone else") from None
        raise
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise _not_a_lock(lock, "is not a regular file")
        if info.st_nlink != 1:
            raise _not_a_lock(lock, f"has {info.st_nlink} hard links")
        if hasattr(os, "geteuid") and info.st_uid != os.geteuid():
            raise _not_a_lock(lock, f"belongs to another user (uid {info.st_uid})")
    except BaseException:
        os.close(fd)
        raise
    return fd


def _acquire(lock: Path) -> int | None:
    """The locked descriptor of ``lock``; ``None`` where the file system has no locks."""
    while True:
        fd = _open_lock(lock)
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
            same = os.fstat(fd).st_ino == os.lstat(lock).st_ino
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

    The lock file is created with mode 0600 and opened without following links: in a shared
    folder, a symbolic link, hard link, FIFO or another user's file planted as
    ``.abnet.lock`` makes the run refuse with an error naming it; nothing is written through
    it.

    Raises:
        ValueError: when another process holds the folder, ``folder`` is a file, its lock
            file is not a regular file of this user, or another user could redirect the
            folder (:func:`abnet.checkpoint.check_output_folder`).
        OSError: when the folder cannot be created or written (e.g. ``PermissionError``).
    """
    folder = Path(folder)
    check_output_folder(folder, f"the run folder {folder}")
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
