"""The explicit method's ``q <= 2`` path compiled to one C loop over the batch (CPU, float64).

:class:`~abnet.qp._explicit.ExplicitQP` calls :func:`forward` and :func:`backward` instead of its
tensor code when ``check_inputs`` says so (``Problem.native``: plain CPU tensors, ``q <= 2``,
``m >= 1``, eager mode). The C source (``_native.c``) computes what the tensor code computes,
formula for formula, with the same tolerances, candidate order and tie-breaking; a batched call
then costs microseconds instead of ~100 dispatched tensor operations (BENCHMARKS.md, section 1).
The results agree to rounding (``tests/qp/test_native.py``), not bit for bit: torch's CPU
kernels fuse multiply-adds and this code does not, so where rounding alone decides between two
active sets with the same ``u`` (a row active with multiplier 0) the two may pick different
ones, and their gradients are then different elements of the generalised derivative.

The source is compiled on first use with the C compiler ``$CC`` (default ``cc``) into
``$ABNET_CACHE`` (default ``~/.cache/abnet``), keyed by a hash of the source and flags, so every
later import loads the cached library. The cache must be private: ``ABNET_CACHE`` an absolute
path, the folder (created with mode 0700) owned by the user and not writable by group or
others (the default folder, when the user's own, is narrowed to 0700); otherwise the library
is neither built nor loaded there (one ``RuntimeWarning`` names the folder) and the tensor code
runs. The library is compiled into a temporary file (created
with ``O_EXCL``) and renamed; its size and SHA-256 are recorded beside it
(``qp_native_<tag>.json``) and checked, with its owner and mode, once per process before it is
loaded: a truncated, altered or planted file is rebuilt, never loaded. Without a compiler, on
Windows, or with ``ABNET_NATIVE=0`` the tensor code runs instead (same results); :func:`library`
tells which. A compiler that fails (or a cache that cannot be written) gives one
``RuntimeWarning`` with the reason.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("_native.c")
# No contraction into fused multiply-adds: the tensor code rounds every product.
FLAGS = ("-O3", "-std=c99", "-fPIC", "-shared", "-ffp-contract=off")
MAX_Q = 2

_f64p = ctypes.c_void_p
_ARGS_FORWARD = [ctypes.c_int64] * 3 + [_f64p] * 4 + [ctypes.c_int] + [ctypes.c_double] * 4
_ARGS_FORWARD += [_f64p] * 5
_ARGS_BACKWARD = [ctypes.c_int64] * 3 + [_f64p] * 11
_ARGS_CHECK = [ctypes.c_int64] * 3 + [_f64p] * 7
_ARGS_INFO = [ctypes.c_int64] * 3 + [_f64p] * 6 + [ctypes.c_double] * 2 + [_f64p] * 2
# abnet_qp_fast / abnet_qp_fast_backward (see _fast.py): pointers and batch strides
_ARGS_FAST = [ctypes.c_int64] * 3 + [ctypes.c_int] + [_f64p, ctypes.c_int64] * 4 + [_f64p] * 3
_ARGS_FAST_BACKWARD = [ctypes.c_int64] * 3 + [ctypes.c_int] * 2 + [_f64p, ctypes.c_int64, _f64p]
_ARGS_FAST_BACKWARD += [_f64p, ctypes.c_int64, ctypes.c_int64] + [_f64p] + [ctypes.c_int64] * 2
_ARGS_FAST_BACKWARD += ([_f64p] + [ctypes.c_int64] * 2) * 3


def _cache_dir() -> Path:
    """The cache folder (absolute or relative as given; :func:`_private_folder` checks it)."""
    root = os.environ.get("ABNET_CACHE")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")  # a relative one is ignored, as the XDG spec says
    return (Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache") / "abnet"


class _Unsafe(Exception):
    """The cache cannot hold a library that this process may load (the reason)."""


def _private_folder(folder: Path) -> None:
    """Create ``folder`` (mode 0700) and check that only this user can write it.

    abnet's own default folder, when this user owns it but others may write it (made so by an
    earlier version under a umask of 002), is narrowed to 0700: every file in it is checked
    before it is loaded, so what others may have put there is rebuilt, never loaded. A folder
    named by ``ABNET_CACHE`` is never changed.
    """
    if not folder.is_absolute():
        name = "ABNET_CACHE=" if os.environ.get("ABNET_CACHE") else "the cache folder "
        raise _Unsafe(f"{name}{folder} is a relative path (it would depend on the working "
                      "folder); set an absolute one")
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = os.stat(folder)
    if not stat.S_ISDIR(info.st_mode):
        raise _Unsafe(f"the cache {folder} is not a folder")
    if info.st_uid != os.geteuid():
        raise _Unsafe(f"the cache {folder} belongs to another user (uid {info.st_uid})")
    if info.st_mode & 0o022 and not os.environ.get("ABNET_CACHE"):
        os.chmod(folder, 0o700)
        info = os.stat(folder)
    if info.st_mode & 0o022:
        raise _Unsafe(f"the cache {folder} is writable by others (mode "
                      f"{stat.S_IMODE(info.st_mode):o}; chmod go-w it)")


def _digest(data: bytes) -> dict[str, object]:
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _verified(path: Path, record: Path) -> bool:
    """Whether ``path`` may be loaded: this user's regular file, not writable by others.

    Its size and SHA-256 must equal those recorded in ``record`` when it was built.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        info = os.fstat(fd)
        if (not stat.S_ISREG(info.st_mode) or info.st_uid != os.geteuid()
                or info.st_mode & 0o022):
            return False
        with os.fdopen(os.dup(fd), "rb") as handle:
            data = handle.read()
    finally:
        os.close(fd)
    try:
        want = json.loads(record.read_text())
    except (OSError, ValueError):
        return False
    return want == _digest(data)


def _atomic(folder: Path, name: str, build: Callable[[str], None]) -> None:
    """``build`` a temporary file (created with O_EXCL in ``folder``), then rename it."""
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        build(tmp)
        os.replace(tmp, folder / name)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def cached_build(stem: str, build: Callable[[str], object]) -> Path:
    """The verified library ``<cache>/<stem>.so``, built by ``build(path)`` where it is not.

    The cache folder is checked (:func:`_private_folder`); a file that fails
    :func:`_verified` against its record ``<stem>.json`` is rebuilt into a temporary file and
    renamed, so that other processes never load a half-written one, and the new record lets
    every later load check the file it maps. Raises ``_Unsafe``, ``OSError`` or
    ``subprocess.SubprocessError`` (from ``build``).
    """
    folder = _cache_dir()
    path, record = folder / f"{stem}.so", folder / f"{stem}.json"
    _private_folder(folder)
    if not _verified(path, record):
        built: dict[str, object] = {}

        def build_to(tmp: str) -> None:
            build(tmp)
            os.chmod(tmp, 0o700)
            built.update(_digest(Path(tmp).read_bytes()))

        _atomic(folder, path.name, build_to)
        _atomic(folder, record.name, lambda tmp: Path(tmp).write_text(json.dumps(built)))
        if not _verified(path, record):
            raise _Unsafe(f"the library built in {folder} changed before it was loaded")
    return path


def failure(err: OSError | subprocess.SubprocessError) -> str:
    """One line saying why a build failed: the compiler's last line of stderr, or the error."""
    detail = getattr(err, "stderr", b"") or b""
    return (detail.decode(errors="replace").strip().splitlines()[-1:] or [str(err)])[0]


def _tag(compiler: str) -> str:
    source = SOURCE.read_bytes()
    return hashlib.sha256(source + " ".join((compiler, *FLAGS)).encode()).hexdigest()[:16]


@functools.cache
def _load(compiler: str) -> ctypes.CDLL | None:
    """Compile (once per source, flags and compiler) and load the library; None on failure."""
    cc = shutil.which(compiler)
    if cc is None or sys.platform == "win32":
        return None
    try:
        path = cached_build(f"qp_native_{_tag(compiler)}", lambda tmp: subprocess.run(
            [cc, *FLAGS, str(SOURCE), "-o", tmp, "-lm"], check=True, capture_output=True,
            timeout=120))
        lib = ctypes.CDLL(str(path))
    except _Unsafe as err:
        warnings.warn(f"abnet.qp: {err}; the C path is off and the tensor code runs instead "
                      "(same results, slower)", RuntimeWarning, stacklevel=2)
        return None
    except (OSError, subprocess.SubprocessError) as err:
        warnings.warn(f"abnet.qp: the C path could not be built or loaded with {cc} "
                      f"({failure(err)}); the tensor code runs instead (same results, slower)",
                      RuntimeWarning, stacklevel=2)
        return None
    lib.abnet_qp_forward.argtypes = _ARGS_FORWARD
    lib.abnet_qp_forward.restype = ctypes.c_int
    lib.abnet_qp_backward.argtypes = _ARGS_BACKWARD
    lib.abnet_qp_backward.restype = None
    lib.abnet_qp_check.argtypes = _ARGS_CHECK
    lib.abnet_qp_check.restype = None
    lib.abnet_qp_info.argtypes = _ARGS_INFO
    lib.abnet_qp_info.restype = None
    lib.abnet_qp_fast.argtypes = _ARGS_FAST
    lib.abnet_qp_fast.restype = ctypes.c_int
    lib.abnet_qp_fast_backward.argtypes = _ARGS_FAST_BACKWARD
    lib.abnet_qp_fast_backward.restype = None
    return lib


# (the environment's own byte mapping where it has one, POSIX: a read of os.environ decodes
# and encodes every key and value, which the batch-1 path of solve_qp would pay per call)
_ENV_BYTES = getattr(os.environ, "_data", None) if os.name == "posix" else None


def env(name: str, default: str) -> str:
    """``os.environ.get(name, default)``, reading the one entry where the platform allows."""
    if isinstance(_ENV_BYTES, dict) and os.environ._data is _ENV_BYTES:  # type: ignore[attr-defined]
        value = _ENV_BYTES.get(name.encode())
        return default if value is None else os.fsdecode(value)
    return os.environ.get(name, default)


def library() -> ctypes.CDLL | None:
    """The loaded C library, or None where the tensor code runs (see the module docstring)."""
    if env("ABNET_NATIVE", "1") == "0":
        return None
    return _load(env("CC", "cc"))


def usable(*tensors: torch.Tensor | None) -> bool:
    """Whether the C path can take these tensors (plain CPU tensors, eager mode).

    Traced or compiled calls (``torch.compile``, ``torch.export``, ONNX export) see fake or
    functional tensor subclasses, or are flagged as compiling, and keep the tensor code; so do
    tensors wrapped by ``torch.func`` transforms.
    """
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return False
    for t in tensors:
        if t is not None and (type(t) is not torch.Tensor or t.device.type != "cpu"
                              or _wrapped(t)):
            return False
    return library() is not None


def _wrapped(t: torch.Tensor) -> bool:
    """Whether ``t`` is a torch.func (vmap, grad, jvp) wrapper, which has no data pointer."""
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def check(
    H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
) -> tuple[list[float], torch.Tensor | None, torch.Tensor | None]:
    """``check_inputs``' magnitudes for ``q <= 2`` in one pass, and ``H`` symmetrised and inverted.

    Args:
        H: ``(..., q, q)`` or ``None``.
        F: ``(..., q)``.
        A: ``(..., m, q)`` with ``m >= 1``.
        b: ``(..., m)``; all four with the same leading shape.

    Returns:
        ``(magnitudes, H_sym, H⁻¹)``: ``[max|H| (with H), max|F|, max|A|, max|b|,
        min_j max|a_j|]`` followed, with ``H``, by ``max|H - Hᵀ|`` and ``min(h_00, det H_sym)``
        (positive iff every ``H`` is positive definite); each ``max|t|`` is NaN where ``t``
        holds a NaN, as ``amax`` (the others are then meaningless). ``H_sym = (H + Hᵀ)/2``
        (detached) and its inverse have the shape of ``H`` (``H⁻¹`` is meaningless where ``H``
        is not positive definite); both are None without ``H``.
    """
    m, q = A.shape[-2:]
    n = F.numel() // q
    H, F, A, b = (None if t is None else t.detach().contiguous() for t in (H, F, A, b))
    H_sym = H_inv = None
    if H is not None:
        H_sym, H_inv = torch.empty_like(H), torch.empty_like(H)
    out = (ctypes.c_double * 7)()
    library().abnet_qp_check(n, m, q, _ptr(H), F.data_ptr(), A.data_ptr(), b.data_ptr(),
                             _ptr(H_sym), _ptr(H_inv), ctypes.addressof(out))
    return list(out[: 7 if H is not None else 4]), H_sym, H_inv


def forward(
    H_inv: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor,
    zero_rows: bool, tolerances: tuple[float, float, float],
) -> tuple[torch.Tensor, ...]:
    """Select, solve and verify a batch of QPs with ``q <= 2`` (see ``_native.c``).

    Args:
        H_inv: ``(N, q, q)`` symmetric inverse of ``H``, or ``None`` for ``H = I``.
        F: ``(N, q)``.
        A: ``(N, m, q)``, ``m >= 1``.
        b: ``(N, m)``.
        zero_rows: whether ``A`` may have zero rows (False: none is zero).
        tolerances: ``(KKT_TOL, PRIMAL_TOL, HADAMARD_TOL)`` of float64.

    Returns:
        ``(u (N, q), found (N,) bool, idx (N, 2) long, lam (N, 2), aux (N, 4))``: the last
        three describe the selected set for :func:`backward`.
    """
    n, m, q = A.shape
    H_inv, F, A, b = (None if t is None else t.contiguous() for t in (H_inv, F, A, b))
    u = F.new_empty(n, q)
    found = torch.empty(n, dtype=torch.bool, device=F.device)
    idx = torch.empty(n, 2, dtype=torch.long, device=F.device)
    lam, aux = F.new_empty(n, 2), F.new_empty(n, 4)
    status = library().abnet_qp_forward(
        n, m, q, _ptr(H_inv), F.data_ptr(), A.data_ptr(), b.data_ptr(), int(zero_rows),
        *tolerances, torch.finfo(torch.float64).tiny, u.data_ptr(), found.data_ptr(),
        idx.data_ptr(), lam.data_ptr(), aux.data_ptr(),
    )
    if status != 0:
        raise MemoryError(f"abnet.qp: no memory for the work arrays of m = {m} rows")
    return u, found, idx, lam, aux


def backward(
    H_inv: torch.Tensor | None, A: torch.Tensor, u: torch.Tensor, idx: torch.Tensor,
    lam: torch.Tensor, aux: torch.Tensor, grad_u: torch.Tensor, need_H: bool,
) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients ``(H, F, A, b)`` of a :func:`forward` call for ``grad_u`` ``(N, q)``.

    ``dL/dH`` is None unless ``need_H``.
    """
    n, m, q = A.shape
    H_inv, A = (None if t is None else t.contiguous() for t in (H_inv, A))
    g = grad_u.to(torch.float64).contiguous()
    gH = u.new_empty(n, q, q) if need_H else None
    gF, gA, gb = u.new_empty(n, q), u.new_empty(n, m, q), u.new_empty(n, m)
    library().abnet_qp_backward(
        n, m, q, _ptr(H_inv), A.data_ptr(), u.data_ptr(), idx.data_ptr(), lam.data_ptr(),
        aux.data_ptr(), g.data_ptr(), _ptr(gH), gF.data_ptr(), gA.data_ptr(), gb.data_ptr(),
    )
    return gH, gF, gA, gb


def info(
    H_inv: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor,
    b_scale: torch.Tensor | None, u: torch.Tensor, active_tol: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``solve_qp``'s ``max_violation (N,)`` and ``active (N, m)`` at ``u`` (see ``_native.c``).

    Args:
        H_inv: ``(N, q, q)`` or ``None``.
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.
        b_scale: ``(N, m)`` row scales of a rescaled problem, or ``None``.
        u: ``(N, q)`` float64, in the units of the stored problem.
        active_tol: relative slack above which a row counts as active.
    """
    n, m, q = A.shape
    H_inv, F, A, b, b_scale, u = (None if t is None else t.detach().contiguous()
                                  for t in (H_inv, F, A, b, b_scale, u))
    worst = u.new_empty(n)
    active = torch.empty(n, m, dtype=torch.bool, device=u.device)
    library().abnet_qp_info(n, m, q, _ptr(H_inv), F.data_ptr(), A.data_ptr(), b.data_ptr(),
                            _ptr(b_scale), u.data_ptr(), active_tol,
                            torch.finfo(torch.float64).tiny, worst.data_ptr(), active.data_ptr())
    return worst, active
