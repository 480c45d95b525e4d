"""Output folders that no other local user can redirect.

abnet writes its outputs (run folders, ``--json``, ``--out`` files) into folders that may sit
in a place other users can write, such as ``/tmp``. There another user can plant, before the
run, a symbolic link under the folder's name (the run would then write wherever it points)
or a folder of their own (and later swap or read its files). :func:`check_output_folder`
refuses, naming the path:

- a symbolic link on the way that belongs to another user (root's links and the user's own
  are followed, as Linux's ``fs.protected_symlinks`` does in sticky folders);
- a folder on the way that every user may write without the sticky bit (anyone could
  rename its entries and put a link in their place);
- an existing output folder of another user inside a folder that every user may write
  (a folder squatted under the expected name).

A user's own symbolic link to a folder of theirs is followed as before.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["check_output_folder"]

_MAX_LINKS = 40  # as the kernel's limit on links followed in one lookup


def _uid() -> int | None:
    return os.geteuid() if hasattr(os, "geteuid") else None


def _open_to_all(info: os.stat_result) -> bool:
    """A folder every user may write and whose entries anyone may rename (no sticky bit)."""
    return bool(info.st_mode & stat.S_IWOTH) and not info.st_mode & stat.S_ISVTX


def check_output_folder(folder: str | os.PathLike[str], what: str = "the output folder") -> None:
    """Refuse an output folder that another local user could redirect (see the module).

    Folders of the path that do not exist yet are not checked (the run creates them).

    Args:
        folder: the folder the outputs go into.
        what: how the error names it (e.g. ``"--out runs/x"``).

    Raises:
        ValueError: naming the link or folder at fault and its owner or mode.
    """
    uid = _uid()
    if uid is None:  # pragma: no cover - not POSIX
        return
    given = Path(folder)
    parts = list(Path(os.path.abspath(given)).parts)
    current = Path(parts.pop(0))
    links = 0
    parent_info = os.lstat(current)
    while parts:
        name = parts.pop(0)
        path = current / name
        try:
            info = os.lstat(path)
        except (FileNotFoundError, NotADirectoryError):
            return
        if stat.S_ISLNK(info.st_mode):
            if info.st_uid not in (uid, 0):
                raise ValueError(f"{what}: {path} is a symbolic link of another user (uid "
                                 f"{info.st_uid}); abnet does not follow it: remove it, or "
                                 "write to a folder only you can write")
            links += 1
            if links > _MAX_LINKS:
                raise ValueError(f"{what}: too many symbolic links at {path}")
            target = Path(os.readlink(path))
            target_parts = list(target.parts)
            if target.is_absolute():
                current = Path(target_parts.pop(0))
                parent_info = os.lstat(current)
            parts = target_parts + parts
            continue
        if name == "..":
            current = current.parent
            parent_info = os.lstat(current)
            continue
        if not stat.S_ISDIR(info.st_mode):
            return  # a file: the caller reports it
        if not parts and info.st_uid != uid and parent_info.st_mode & stat.S_IWOTH:
            raise ValueError(f"{what}: {path} belongs to another user (uid {info.st_uid}) in "
                             f"{current}, a folder every user may write; it may have been put "
                             "there for this run: write to a folder of your own")
        if _open_to_all(info):
            raise ValueError(f"{what}: {path} may be written by every user and has no sticky "
                             f"bit (mode {stat.S_IMODE(info.st_mode):04o}): anyone could replace "
                             "what abnet writes there; chmod o-w or +t it, or write elsewhere")
        current, parent_info = path, info
