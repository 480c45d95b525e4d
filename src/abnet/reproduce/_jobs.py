"""What every reproduction shares: the worker pool and the output folder's cache files.

A reproduction caches each finished piece (a trained model, a closed-loop test) in its output
folder, keyed by what produced it; a corrupt or unreadable cache file is said on stderr and
computed again, never trusted and never fatal.
"""

from __future__ import annotations

import json
import sys
import zipfile
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["read_cached_json", "read_npz", "run_jobs", "say"]


def say(message: str) -> None:
    """A progress line on stderr (the tables go to stdout)."""
    print(message, file=sys.stderr, flush=True)


def _with_threads(fn: Callable[[dict[str, Any]], Any], job: dict[str, Any]) -> Any:
    torch.set_num_threads(int(job["threads"]))
    return fn(job)


def run_jobs(fn: Callable[[dict[str, Any]], Any], jobs: list[dict[str, Any]],
             workers: int) -> Iterator[Any]:
    """Yield ``fn(job)`` for every job: in this process, or from a pool of ``workers``.

    Each job runs with ``job["threads"]`` torch threads. ``fn`` must be a module-level
    function (the pool pickles it); results come in the order the jobs finish.
    """
    run = partial(_with_threads, fn)
    if workers == 1 or len(jobs) <= 1:
        yield from map(run, jobs)
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # fork + torch threads can deadlock
    with ctx.Pool(min(workers, len(jobs))) as pool:
        yield from pool.imap_unordered(run, jobs)


def read_cached_json(path: Path) -> dict[str, Any] | None:
    """A cached JSON object, or ``None`` (said on stderr, naming the file) when it is corrupt.

    A missing file is ``None`` too; the caller recomputes the entry either way.
    """
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        say(f"the cached file {path} is corrupt ({type(err).__name__}: {err}); computing it "
            "again")
        return None
    if not isinstance(value, dict):
        say(f"the cached file {path} holds a {type(value).__name__}, not an object; computing "
            "it again")
        return None
    return value


def read_npz(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of a cached rollout, or ``None`` (said on stderr) when it is unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as err:
        say(f"the cached rollout {path} is unreadable ({type(err).__name__}: "
            f"{' '.join(str(err).split())[:120]}); computing it again")
        return None
