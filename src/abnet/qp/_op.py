"""``solve_qp``'s small-problem path as one C++ operator with its own autograd node.

:func:`operator` gives ``abnet_qp::fast_qp(H, F, A, b, auto_method) -> (u, status)``
(``_op.cpp``), which does in C++ what :func:`abnet.qp._fast.solve` does in Python after its
type checks: the shape, dtype, device and stride checks, the call of ``abnet_qp_fast``
(``_native.c``, compiled with the C library's flags and linked in) and, where an input needs a
gradient, an autograd node implemented in C++ whose backward calls
``abnet_qp_fast_backward``. The numbers are the C library's, bit for bit; what it removes is
the Python around them: at batch 1 a forward and backward pass costs ~0.13 ms instead of
~0.21 ms on the development machine, of which ~0.10 ms is the caller's own clones, loss and
``backward()`` (BENCHMARKS.md, section 1, "Batch 1").

The library is compiled on the first call that needs a gradient (calls without one use it
once it is loaded, and never build it) against the installed torch (its headers ship with every
wheel) with ``$CXX`` (default ``c++``) and ``$CC``, once per source, torch version and
compiler, into the private cache of the C library (``$ABNET_CACHE``, see
:mod:`abnet.qp._native`: same folder checks, temporary file and rename, size and SHA-256
checked before it is loaded). The build takes ~15 s on one core and prints one line to stderr
when it starts. Where it fails, a ``qp_op_<tag>.failed`` file beside it keeps later processes
from trying again (delete it to retry) and the Python node of :mod:`abnet.qp._fast` runs (the
same numbers). Linux only; ``ABNET_NATIVE=0`` turns it off with the C library.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import subprocess
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

from . import _native
from ._check import AUTO_MAX_M, EXPLICIT_MAX_COND, SCALE_ABOVE, SCALE_BELOW, SYMMETRY_TOL
from ._explicit import HADAMARD_TOL, KKT_TOL, PRIMAL_TOL

SOURCE = Path(__file__).with_name("_op.cpp")
CXX_FLAGS = ("-O2", "-std=c++17", "-fPIC", "-shared", "-w")
# the C source as the C library compiles it, to an object file
_C_FLAGS = tuple(flag for flag in _native.FLAGS if flag != "-shared") + ("-c",)

# (the operator, its library file) registered in this process (a namespace can be registered
# once per process), or None
_loaded: tuple[Callable[..., tuple[torch.Tensor, int]], Path] | None = None


def _torch_paths() -> tuple[list[Path], Path]:
    root = Path(torch.__file__).resolve().parent
    return [root / "include", root / "include" / "torch" / "csrc" / "api" / "include"], root / "lib"


def _abi() -> str:
    return f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"


def _tag(cc: str, cxx: str) -> str:
    parts = [SOURCE.read_bytes(), _native.SOURCE.read_bytes(),
             " ".join((cc, *_C_FLAGS, cxx, *CXX_FLAGS, _abi(), torch.__version__)).encode()]
    return hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]


def _build(cc: list[str], cxx: list[str], out: str) -> None:
    """Compile to ``out`` with the commands ``cc`` and ``cxx`` (``_native.compiler_command``)."""
    includes, lib = _torch_paths()
    print("abnet.qp: compiling the C++ operator of solve_qp's small-problem path "
          "(once per torch version, ~15 s)", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory(prefix="abnet-op-") as work:
        obj = os.path.join(work, "native.o")
        subprocess.run([*cc, *_C_FLAGS, str(_native.SOURCE), "-o", obj], check=True,
                       capture_output=True, timeout=120)
        subprocess.run([*cxx, *CXX_FLAGS, _abi(), *(f"-I{p}" for p in includes), str(SOURCE),
                        obj, "-o", out, f"-L{lib}", "-lc10", "-ltorch_cpu", "-lm"],
                       check=True, capture_output=True, timeout=900)


def limits(dtype: torch.dtype) -> tuple[float, ...]:
    """The tolerances of ``abnet_qp_fast`` (``_native.c``) for inputs of ``dtype``."""
    f64 = torch.float64
    return (KKT_TOL[f64], PRIMAL_TOL[f64], HADAMARD_TOL[f64], torch.finfo(f64).tiny,
            SYMMETRY_TOL[dtype], EXPLICIT_MAX_COND, SCALE_ABOVE, SCALE_BELOW)


def _set_limits() -> None:
    torch.ops.abnet_qp.set_limits(list(limits(torch.float64)), list(limits(torch.float32)),
                                  [AUTO_MAX_M[1], AUTO_MAX_M[2]])


_lock = threading.Lock()


@functools.cache
def _load(cc: str, cxx: str) -> Callable[..., tuple[torch.Tensor, int]] | None:
    """Build (once per tag) and load the operator; None where it cannot (see the docstring)."""
    with _lock:  # (threads calling first at once: one build, one registration)
        return _loaded[0] if _loaded is not None else _build_and_load(cc, cxx)


def _load_library(name: str) -> None:
    """``torch.ops.load_library(name)`` without its ``os.path.realpath(name)``.

    That would turn ``/proc/self/fd/N`` (``_native._load_exactly``: the bytes checked) back
    into the cache path, or into a memory file's name that cannot be opened.
    """
    ctypes.CDLL(name)  # (runs the library's static initialisers: the operator's registration)
    torch.ops.loaded_libraries.add(name)


def _build_and_load(cc: str, cxx: str) -> Callable[..., tuple[torch.Tensor, int]] | None:
    """:func:`_load`'s work: ``cc``, ``cxx`` are the values of ``$CC``, ``$CXX``.

    Both are split into words as a shell would (``_native.compiler_command``). Without a C
    compiler or with an unsafe cache this is silent: the C library, which the Python node
    calls next, warns once about either. A C++ compiler named by ``$CXX`` and not found gives
    one warning; without ``$CXX`` and ``c++`` the Python node runs silently.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        c = _native.compiler_command("CC", cc, "cc")
    except _native.NoCompiler:
        return None
    try:
        cpp = _native.compiler_command("CXX", cxx, "c++")
    except _native.NoCompiler as err:
        if os.environ.get("CXX", "").strip():
            warnings.warn(f"abnet.qp: no C++ compiler ({err}); the Python node runs instead "
                          "(same results, slower): set CXX to a C++ compiler",
                          RuntimeWarning, stacklevel=2)
        return None
    stem = f"qp_op_{_tag(cc, cxx)}"
    folder = _native._cache_dir()
    failed = folder / f"{stem}.failed"
    try:
        _native._private_folder(folder)  # (a marker counts only in a folder no one else writes)
    except _native._Unsafe:
        return None
    try:
        if failed.is_file():
            return None
        path, _ = _native.cached_build(stem, functools.partial(_build, c, cpp), _load_library)
    except _native._Unsafe as err:
        warnings.warn(f"abnet.qp: {err}; the C++ operator is off and the Python node runs "
                      "instead (same results, slower)", RuntimeWarning, stacklevel=2)
        return None
    except (OSError, subprocess.SubprocessError) as err:
        detail = _native.failure(err)
        try:  # (a folder that cannot be written gets no marker: tried again next process)
            failed.write_text(f"{detail}\n")
        except OSError:
            pass
        warnings.warn(f"abnet.qp: the C++ operator could not be built or loaded with {cpp[0]} "
                      f"({detail}); the Python node runs instead (same results, slower); "
                      f"delete {failed} to try again", RuntimeWarning, stacklevel=2)
        return None
    _set_limits()
    global _loaded
    _loaded = (torch.ops.abnet_qp.fast_qp.default, path)
    return _loaded[0]


def _loaded_files() -> tuple[Path, Path]:
    """The library this process loaded and its record (after :func:`operator`)."""
    assert _loaded is not None
    return _loaded[1], _loaded[1].with_suffix(".json")


def operator(build: bool = True) -> Callable[..., tuple[torch.Tensor, int]] | None:
    """``abnet_qp::fast_qp``, built and loaded on first use, or None (see the docstring).

    ``fast_qp(H | None, F, A, b, auto_method) -> (u, status)``: status 0 where ``u`` is
    ``solve_qp(H, F, A, b, method="auto" if auto_method else "explicit")``; 1 where the
    inputs' shapes, dtypes, devices or strides are not the small-problem path's, 2 where its
    C code declines their values (the caller then solves by the general path).

    With ``build=False`` only an operator this process has already loaded is returned: the
    calls without gradients (where the Python around the C call is small) never build it.
    """
    native = _native.env("ABNET_NATIVE", "1")
    if native != "1" and not _native.enabled(native):  # (ValueError for a value it does not take)
        return None
    if not build:
        return None if _loaded is None else _loaded[0]
    return _load(_native.env("CC", "cc"), _native.env("CXX", "c++"))
