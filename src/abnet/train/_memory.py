"""Keep freed memory in the process during training (glibc's ``mallopt``).

A training step allocates and frees the same large tensors every step (an ABNet-100
activation of the manipulator plan: ``(100, 128, 256)`` float32, 13 MB). glibc hands such
blocks back to the kernel when they are freed (``munmap``, or trimming the top of the heap),
so the next step takes a page fault for every 4 KB page of them and the kernel zeroes it
again. Measured (``benchmarks/malloc_faults.py``): ~19,000 page faults per ABNet-100 step,
16-33% of the run's CPU time in the kernel.

:func:`keep_freed_memory` sets glibc's mmap threshold to its maximum (32 MB: smaller blocks
come from the heap) and the trim threshold to 1 GiB (freed heap memory stays for reuse), the
two settings together; setting the trim threshold alone turns off glibc's adaptive mmap
threshold and makes it worse. The cost is memory: the process keeps its peak heap (up to
1 GiB more than in use) instead of returning it to the system. Results are unchanged (the
allocator only decides where memory comes from). ``ABNET_KEEP_FREED_MEMORY=0`` leaves
glibc's defaults; other C libraries are left alone.
"""

from __future__ import annotations

import ctypes
import os
import platform

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1  # <malloc.h>
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 32 * 2**20  # glibc's largest allowed value on 64-bit systems
_TRIM_THRESHOLD = 2**30
_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Tune glibc's allocator once per process so freed blocks are reused (see module doc).

    Returns:
        Whether the settings are in effect: False without glibc, when glibc refuses them, or
        with ``ABNET_KEEP_FREED_MEMORY=0``.
    """
    global _applied
    if _applied is None:
        _applied = False
        if (os.environ.get("ABNET_KEEP_FREED_MEMORY", "1") != "0"
                and platform.libc_ver()[0] == "glibc"):
            mallopt = ctypes.CDLL(None).mallopt
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            _applied = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(
                mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    return _applied
