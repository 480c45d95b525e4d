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

The source is compiled on first use with the C compiler ``$CC`` (default ``cc``; split into
words as a shell would, so ``CC="ccache gcc"`` or ``CC="gcc -m64"`` work: the words after the
first come before abnet's flags) into ``$ABNET_CACHE`` (default ``~/.cache/abnet``), keyed by a
hash of the source and flags, so every later import loads the cached library. The cache must be
private, and so must the way to it (:func:`_private_folder`): ``ABNET_CACHE`` an absolute path
to a folder (created with mode 0700) owned by the user and not writable by group or others
(the default folder, when the user's own, is narrowed to 0700), and on the way to it no
symbolic link of another user (root's and one's own are followed) and no folder that belongs
to another user (root's are fine) or that others may write, unless it has the sticky bit (as
``/tmp``); a folder its group may write counts as the user's own only where that group is the
user's private group. Otherwise the library is neither built nor loaded there (one
``RuntimeWarning`` names the part of the path at fault and why) and the tensor code runs. The
library is compiled into a temporary file (created with ``O_EXCL``) and renamed; its size and
SHA-256 are recorded beside it (``qp_native_<tag>.json``) and checked, with its owner and mode,
once per process, on the bytes read from one open descriptor, and those very bytes are loaded
(:func:`_load_exactly`): a truncated, altered, planted or swapped-in file is rebuilt, never
loaded. On Windows or with ``ABNET_NATIVE`` off the tensor code runs instead (same results);
without a C compiler too, with one ``RuntimeWarning`` saying how to fix it (set ``CC``, or
``ABNET_NATIVE=0`` to silence it); :func:`library` tells which. A compiler that fails (or a
cache that cannot be written) gives one ``RuntimeWarning`` with the reason. ``ABNET_NATIVE``
takes ``0``/``1``, ``no``/``yes``, ``false``/``true``, ``off``/``on`` in any case (empty:
``1``); any other value is a ``ValueError`` naming the variable and the values it takes
(:func:`enabled`), raised by every call that looks for the C path (``solve_qp`` on CPU tensors)
as for a misspelt argument, not a warning: a switch misread either way would go unnoticed.
The checks run when the library is loaded, once per process; a call that finds it loaded reads
two environment entries only.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import torch

T = TypeVar("T")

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


_MAX_LINKS = 40  # as the kernel's limit on links followed in one lookup


def _private_group(gid: int) -> bool:
    """Whether group ``gid`` is this user's private group: named as the user, no other member.

    (Where each user has a group of their own, a umask of 002 makes ``~/.cache`` group-writable
    and only the user can write it.)
    """
    try:
        import grp
        import pwd

        user = pwd.getpwuid(os.geteuid()).pw_name
        group = grp.getgrgid(gid)
    except (ImportError, KeyError):
        return False
    return gid == os.getegid() and group.gr_name == user and set(group.gr_mem) <= {user}


def _on_the_way(path: Path, info: os.stat_result, what: str) -> None:
    """Check a folder on the way to the cache: none but this user (and root) may rename in it."""
    if info.st_uid not in (os.geteuid(), 0):
        raise _Unsafe(f"{what}: {path} on its way belongs to another user (uid {info.st_uid}), "
                      "who could replace what is inside; use a folder of your own")
    mode = info.st_mode
    others = mode & stat.S_IWOTH or (mode & stat.S_IWGRP and not _private_group(info.st_gid))
    if others and not mode & stat.S_ISVTX:
        raise _Unsafe(f"{what}: {path} on its way may be written by other users (mode "
                      f"{stat.S_IMODE(mode):04o}, no sticky bit), who could replace what is "
                      "inside; chmod go-w or +t it, or use another folder")


def _private_folder(folder: Path) -> None:
    """Create ``folder`` (mode 0700) and check that only this user can change it or its way.

    Every part of the path is checked from ``/`` down, without following a link before its
    owner is checked: a symbolic link is followed (its target's parts checked in turn) only
    where it belongs to this user or root, as Linux's ``fs.protected_symlinks`` does in
    sticky folders; a folder on the way must belong to this user or root and, where others may
    write it, have the sticky bit (:func:`_on_the_way`); a missing folder is created (0700)
    once its parent has passed, so no one else can have made it. The cache itself must be a
    folder of this user that group and others may not write.

    abnet's own default folder, when this user owns it but others may write it (made so by an
    earlier version under a umask of 002), is narrowed to 0700: every file in it is checked
    before it is loaded, so what others may have put there is rebuilt, never loaded. A folder
    named by ``ABNET_CACHE`` is never changed.
    """
    named = bool(os.environ.get("ABNET_CACHE"))
    what = f"ABNET_CACHE={folder}" if named else f"the cache folder {folder}"
    if not folder.is_absolute():
        raise _Unsafe(f"{what} is a relative path (it would depend on the working folder); "
                      "set an absolute one")
    uid = os.geteuid()
    parts = list(folder.parts)
    current = Path(parts.pop(0))
    _on_the_way(current, os.lstat(current), what)
    links = 0
    while parts:
        name = parts.pop(0)
        if name == "..":  # (current holds no link: its parent is the one the kernel finds)
            current = current.parent
            continue
        path = current / name
        try:
            info = os.lstat(path)
        except FileNotFoundError:
            try:
                os.mkdir(path, 0o700)
            except FileExistsError:  # (made meanwhile by this user: its parent passed)
                pass
            info = os.lstat(path)
        if stat.S_ISLNK(info.st_mode):
            if info.st_uid not in (uid, 0):
                raise _Unsafe(f"{what}: {path} is a symbolic link of another user (uid "
                              f"{info.st_uid}), not followed; use a folder of your own")
            links += 1
            if links > _MAX_LINKS:
                raise _Unsafe(f"{what}: too many symbolic links at {path}")
            target = Path(os.readlink(path))
            if target.is_absolute():
                current = Path(target.anchor)
                _on_the_way(current, os.lstat(current), what)
            parts = [*target.parts[1 if target.is_absolute() else 0:], *parts]
            continue
        if not stat.S_ISDIR(info.st_mode):
            raise _Unsafe(f"{what}: {path} is not a folder" if parts or path != folder
                          else f"{what} is not a folder")
        if parts:
            _on_the_way(path, info, what)
        current = path
    info = os.lstat(current)
    if info.st_uid != uid:
        raise _Unsafe(f"the cache {folder} belongs to another user (uid {info.st_uid})")
    if info.st_mode & 0o022 and not named:
        os.chmod(current, 0o700)
        info = os.lstat(current)
    if info.st_mode & 0o022:
        raise _Unsafe(f"the cache {folder} is writable by others (mode "
                      f"{stat.S_IMODE(info.st_mode):o}; chmod go-w it)")


def _digest(data: bytes) -> dict[str, object]:
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _read_verified(path: Path, record: Path) -> tuple[int, bytes] | None:
    """``path`` opened and read, where it may be loaded: ``(descriptor, bytes)``, else None.

    It must be this user's regular file (not a link), not writable by others, and the size
    and SHA-256 of the bytes read from the descriptor must equal those recorded in ``record``
    when it was built. The descriptor is left open for :func:`_load_exactly`.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | os.O_CLOEXEC)
    except OSError:
        return None
    ok = False
    try:
        info = os.fstat(fd)
        if (stat.S_ISREG(info.st_mode) and info.st_uid == os.geteuid()
                and not info.st_mode & 0o022):
            with os.fdopen(os.dup(fd), "rb") as handle:
                data = handle.read()
            ok = json.loads(record.read_text()) == _digest(data)
    except (OSError, ValueError):
        pass
    finally:
        if not ok:
            os.close(fd)
    return (fd, data) if ok else None


def _sealed_copy(data: bytes) -> int | None:
    """A Linux memory file holding ``data``, sealed (no write, grow or shrink), or None."""
    create = getattr(os, "memfd_create", None)
    if create is None:
        return None
    import fcntl

    try:
        fd = create("abnet-qp", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
    except OSError:
        return None
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        fcntl.fcntl(fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW
                    | fcntl.F_SEAL_WRITE | fcntl.F_SEAL_SEAL)
    except OSError:
        os.close(fd)
        return None
    return fd


# descriptors of the libraries loaded by /proc/self/fd/N, open for the life of the process:
# the dynamic loader knows a library by the name it was opened by, and would hand back the
# old one for another file opened later under a reused number
_KEPT: list[int] = []


def _load_exactly(path: Path, fd: int, data: bytes, load: Callable[[str], T]) -> T:
    """``load`` (``ctypes.CDLL``, ``torch.ops.load_library``) the bytes checked, not the path.

    The cache path is not opened again after :func:`_read_verified` (a file renamed into it
    meanwhile would be loaded instead). On Linux the bytes read and hashed are copied into a
    sealed memory file (:func:`_sealed_copy`) that ``load`` opens as ``/proc/self/fd/N``:
    exactly what was hashed is mapped. Where memory files are missing or may not be mapped
    executable (``vm.memfd_noexec``), ``load`` opens ``fd`` itself as ``/proc/self/fd/N``: the
    file that was read, which only this user may write (its owner and mode were checked).
    Elsewhere (no ``/proc``: macOS) the path is loaded; :func:`_private_folder` has made sure
    that only this user can rename anything into it or into the folders on its way.
    """
    try:
        if not os.path.isdir("/proc/self/fd"):
            return load(str(path))
        copy = _sealed_copy(data)
        if copy is not None:
            try:
                loaded = load(f"/proc/self/fd/{copy}")
            except OSError:  # (then the file's own descriptor, below)
                os.close(copy)
            else:
                _KEPT.append(copy)
                return loaded
        loaded = load(f"/proc/self/fd/{fd}")
        _KEPT.append(fd)
        fd = -1
        return loaded
    finally:
        if fd >= 0:
            os.close(fd)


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


def cached_build(stem: str, build: Callable[[str], object],
                 load: Callable[[str], T]) -> tuple[Path, T]:
    """The verified library ``<cache>/<stem>.so``, built by ``build(path)`` where it is not.

    The cache folder is checked (:func:`_private_folder`); a file that fails
    :func:`_read_verified` against its record ``<stem>.json`` is rebuilt into a temporary file
    and renamed, so that other processes never load a half-written one, and the new record lets
    every later load check the file it maps. Returns the path and what ``load`` returned for
    the bytes checked (:func:`_load_exactly`). Raises ``_Unsafe``, ``OSError`` or
    ``subprocess.SubprocessError`` (from ``build`` or ``load``).
    """
    folder = _cache_dir()
    path, record = folder / f"{stem}.so", folder / f"{stem}.json"
    _private_folder(folder)
    opened = _read_verified(path, record)
    if opened is None:
        built: dict[str, object] = {}

        def build_to(tmp: str) -> None:
            build(tmp)
            os.chmod(tmp, 0o700)
            built.update(_digest(Path(tmp).read_bytes()))

        _atomic(folder, path.name, build_to)
        _atomic(folder, record.name, lambda tmp: Path(tmp).write_text(json.dumps(built)))
        opened = _read_verified(path, record)
        if opened is None:
            raise _Unsafe(f"the library built in {folder} changed before it was loaded")
    return path, _load_exactly(path, *opened, load)


class NoCompiler(Exception):
    """``$CC`` or ``$CXX`` names no compiler that can be run (the reason)."""


def compiler_command(variable: str, value: str, default: str) -> list[str]:
    """``$CC`` or ``$CXX`` as a command: its words, as a shell splits them, the first on PATH.

    ``value`` is the variable's value (empty: ``default``); raises :class:`NoCompiler` naming
    the variable where it cannot be split or its first word is not found.
    """
    try:
        words = shlex.split(value) or shlex.split(default)
    except ValueError as err:
        raise NoCompiler(f"{variable}={value!r} cannot be split into words as a shell "
                         f"would: {err}") from None
    found = shutil.which(words[0])
    if found is None:
        where = "" if os.sep in words[0] else " on PATH"
        if os.environ.get(variable, "").strip():
            raise NoCompiler(f"{variable}={value!r}: {words[0]} is not found{where}")
        unset = "empty" if variable in os.environ else "not set"
        raise NoCompiler(f"{words[0]} is not found{where}; {variable} is {unset}")
    return [found, *words[1:]]


def failure(err: OSError | subprocess.SubprocessError) -> str:
    """One line saying why a build failed: the compiler's last line of stderr, or the error."""
    detail = getattr(err, "stderr", b"") or b""
    return (detail.decode(errors="replace").strip().splitlines()[-1:] or [str(err)])[0]


def _tag(compiler: str) -> str:
    source = SOURCE.read_bytes()
    return hashlib.sha256(source + " ".join((compiler, *FLAGS)).encode()).hexdigest()[:16]


@functools.cache
def _load(compiler: str) -> ctypes.CDLL | None:
    """Compile (once per source, flags and compiler) and load the library; None on failure.

    ``compiler`` is the value of ``$CC`` (see :func:`compiler_command`).
    """
    if sys.platform == "win32":
        return None
    try:
        cc = compiler_command("CC", compiler, "cc")
    except NoCompiler as err:
        warnings.warn(f"abnet.qp: no C compiler ({err}); the tensor code runs instead (same "
                      "results, slower): set CC to a C compiler, or ABNET_NATIVE=0 to silence "
                      "this", RuntimeWarning, stacklevel=2)
        return None
    try:
        _, lib = cached_build(f"qp_native_{_tag(compiler)}", lambda tmp: subprocess.run(
            [*cc, *FLAGS, str(SOURCE), "-o", tmp, "-lm"], check=True, capture_output=True,
            timeout=120), ctypes.CDLL)
    except _Unsafe as err:
        warnings.warn(f"abnet.qp: {err}; the C path is off and the tensor code runs instead "
                      "(same results, slower)", RuntimeWarning, stacklevel=2)
        return None
    except (OSError, subprocess.SubprocessError) as err:
        warnings.warn(f"abnet.qp: the C path could not be built or loaded with "
                      f"{shlex.join(cc)} ({failure(err)}); the tensor code runs instead (same "
                      "results, slower)", RuntimeWarning, stacklevel=2)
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


_SWITCH = {"0": False, "no": False, "false": False, "off": False,
           "1": True, "yes": True, "true": True, "on": True, "": True}


@functools.cache
def enabled(value: str) -> bool:
    """Whether ``ABNET_NATIVE=value`` leaves the compiled code on (see the module docstring).

    Raises:
        ValueError: naming the variable and the values it takes, for any other value.
    """
    on = _SWITCH.get(value.strip().lower())
    if on is None:
        raise ValueError("ABNET_NATIVE must be one of 0, 1, false, true, no, yes, off, on (any "
                         f"case; empty: 1), received {value!r}")
    return on


def library() -> ctypes.CDLL | None:
    """The loaded C library, or None where the tensor code runs (see the module docstring).

    Raises:
        ValueError: where ``ABNET_NATIVE`` has a value it does not take.
    """
    native = env("ABNET_NATIVE", "1")
    if native != "1" and not enabled(native):  # (the default without a call)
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
