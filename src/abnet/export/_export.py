"""A trained safe policy as one graph: ``torch.export`` (``.pt2``), AOTInductor and ONNX.

The graph maps raw ``state (B, n)`` and ``goal (B, g)`` to the applied control ``u (B, q)`` and
a per-sample flag ``feasible (B,)``: input normalisation, the heads, the HOCBF rows, every QP and
the fusion, with nothing left in Python. Two parts of the library do not trace as they are
and get a graph form here:

* the HOCBF rows are computed by the library itself (reverse-mode autodiff, which
  ``torch.export`` records as plain tensor operations);
* the QP solver's data-dependent branches (the selection of an active set, the second
  opinion, the least-violation solve of infeasible samples) become :func:`graph_qp`: every
  candidate active set of the QP is solved for the whole batch and the optimal one is picked
  with masks, and infeasible samples get the exact optimum of the least-violation problem
  by the same enumeration. Both work in float64, like :func:`abnet.qp.solve_qp`.

The ``aoti`` format compiles that same ``torch.export`` program ahead of time with
AOTInductor into a package of native code (``.pt2``, loadable from Python with
:func:`load_exported` or from C++ with libtorch's ``AOTIModelPackageLoader``).

The reference is :func:`policy_control` (``TrainedPolicy.control``); :func:`export_policy`
checks the written file against it.

A sample whose state or goal holds a NaN or an infinity gets ``feasible = False`` and the
fallback control ``u = 0`` (every component zero), computed inside the graph with masks, so
every format does the same; the other samples of the batch are untouched. So does a sample
that eager :func:`policy_control` refuses with an error although its inputs are finite: a
QP whose ``H``, ``F``, ``A`` or ``b`` is not finite (an overflow, e.g. a state of ``1e155``),
whose ``b`` is beyond the float64 range of its rows, or whose learned ``H`` is not positive
definite to float64 accuracy.

Every file carries an abnet record (``abnet.json`` in a ``.pt2`` archive, the ``abnet`` entry
of an ONNX model's ``metadata_props``) with its format, dtype, kind (``"policy"``, or
``"filter"`` for a safety filter written by :func:`abnet.export.export_filter`), input names
and sizes and the abnet version: :func:`load_exported` takes the format and the inputs from it.
The writing, the lock, the check against eager PyTorch and the loader here serve both kinds.
"""

from __future__ import annotations

import contextlib
import copy
import errno
import fcntl
import hashlib
import json
import math
import os
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..checkpoint import check_output_folder
from ..qp import graph_qp
from ..train import load_policy
from ..train._control import ABNET_MODELS as _ABNET_MODELS
from ..train._control import policy_control

__all__ = [
    "EXPORT_FORMATS",
    "ExportInfo",
    "SafePolicyGraph",
    "export_policy",
    "load_exported",
]

EXPORT_FORMATS = ("onnx", "pt2", "aoti")
INPUT_NAMES = ("state", "goal")
FILTER_INPUT_NAMES = ("x", "u_nom")
OUTPUT_NAMES = ("u", "feasible")
# Each kind of exported file: its input names and the record's keys of their sizes.
KINDS = {"policy": (INPUT_NAMES, ("state_dim", "goal_dim")),
         "filter": (FILTER_INPUT_NAMES, ("state_dim", "control_dim"))}
# Models whose test-time control is one deterministic function of (state, goal).
_EXPORTABLE = ("e2e", "e2e-dr", "dfb", "bnet", "bnet-up", "abnet", "abnet-sc")
_NOT_EXPORTABLE = {"e2e-mcd": "its test-time control averages random dropout samples"}


@dataclass(frozen=True)
class ExportInfo:
    """What an export wrote and how it was checked.

    Returned by :func:`export_policy` and :func:`abnet.export.export_filter`.

    Attributes:
        path: the written file.
        format: ``"onnx"``, ``"pt2"`` or ``"aoti"``.
        model: the registry name of the exported model, or ``"safety-filter"``.
        dtype: dtype of the graph's inputs and outputs (``"float64"`` or ``"float32"``).
        checked: number of states at which the file was compared with eager PyTorch
            (:func:`policy_control`, or the :class:`~abnet.cbf.SafetyFilter` itself; 0: not
            checked, e.g. ONNX without ``onnxruntime``).
        max_error: largest ``|u_file - u_torch|`` over the checked states (NaN if unchecked).
        flag_mismatches: checked states whose feasibility flags differ.
    """

    path: Path
    format: str
    model: str
    dtype: str
    checked: int
    max_error: float
    flag_mismatches: int


# ------------------------------------------------------------------------------ the graph
class SafePolicyGraph(nn.Module):
    """A trained policy as a traceable module: ``forward(state, goal) -> (u, feasible)``.

    Holds a copy of the policy in ``dtype`` and the normalisation statistics; the QPs are
    :func:`graph_qp`. Equal to :func:`policy_control` of the same policy in ``dtype``.

    Args:
        trained: a :class:`abnet.train.TrainedPolicy` of an exportable model (``e2e``,
            ``e2e-dr``, ``dfb``, ``bnet``, ``bnet-up``, ``abnet``, ``abnet-sc``).
        dtype: dtype of the inputs, the weights and ``u``.
    """

    def __init__(self, trained: Any, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        name = trained.policy.name
        if name in _NOT_EXPORTABLE:
            raise ValueError(f"model {name!r} cannot be exported: {_NOT_EXPORTABLE[name]}; "
                             f"exportable models: {', '.join(_EXPORTABLE)}")
        if name not in _EXPORTABLE:
            raise ValueError(f"model {name!r} cannot be exported; exportable models: "
                             f"{', '.join(_EXPORTABLE)}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.policy = copy.deepcopy(trained.policy).to(dtype).eval()
        self.env = trained.task.make_env()
        # (names that no intermediate value of the graph takes: ONNX needs unique names)
        self.register_buffer("input_mean", trained.stats.mean.to(torch.float64))
        self.register_buffer("input_std", trained.stats.std.to(torch.float64))
        self.name = name
        self.eval()

    def forward(self, state: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        """Control and feasibility flag.

        A sample whose state or goal is not finite (NaN or ±inf anywhere) gets the fallback
        control ``u = 0`` and ``feasible = False``; it is computed from a zero input in its
        place (masks, no data-dependent branch), so the other samples are unchanged. So does
        a sample whose control comes out non-finite from finite inputs (an overflow inside),
        and one with a QP that :func:`abnet.qp.solve_qp` refuses (data not finite, ``b``
        beyond the range of its rows, ``H`` not positive definite), where eager
        :func:`policy_control` raises.

        Args:
            state: ``(B, n)`` true states.
            goal: ``(B, g)`` goals.

        Returns:
            ``u (B, q)`` and ``feasible (B,)`` bool.
        """
        finite = torch.isfinite(state).all(-1) & torch.isfinite(goal).all(-1)  # (B,)
        state = torch.where(finite[:, None], state, torch.zeros_like(state))
        goal = torch.where(finite[:, None], goal, torch.zeros_like(goal))
        u, feasible, solvable = self._control(state, goal)
        # a finite input can still overflow inside (e.g. a state of 1e300): not a control
        ok = finite & solvable & torch.isfinite(u).all(-1)
        return torch.where(ok[:, None], u, torch.zeros_like(u)), feasible & ok

    def _control(self, state: Tensor, goal: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`forward` of finite inputs: ``u``, ``feasible`` and ``solvable (B,)``.

        ``solvable``: every QP of the sample is one :func:`abnet.qp.solve_qp` accepts (see
        :func:`_solvable`); eager :func:`policy_control` refuses the others with an error.
        """
        dtype = state.dtype
        obs = self.env.observation(state.to(torch.float64), goal.to(torch.float64))
        z = ((obs - self.input_mean) / self.input_std).to(dtype)
        x = state
        policy = self.policy
        if self.name in _ABNET_MODELS:
            # a per-head input: batched products (ONNX MatMul) instead of the shared input's
            # einsum, which ONNX Runtime runs slower; input_subsets masks each head's copy
            z_heads = policy.head_inputs(z.expand(policy.heads, *z.shape), z)[0]
            u_heads, feasible, solvable = self._abnet(policy.net, x, z, z_heads)
            if self.name != "bnet-up":  # eq. (9), as a product and a sum (no ONNX Einsum)
                u = (policy.net.weights[:, None, None] * u_heads).sum(0)
            elif policy.heads == 1:
                u = u_heads[0]
            else:
                from ..models import kde_mode

                u = kde_mode(u_heads, grid=int(policy.options["grid"]))
            return u, feasible, solvable
        if self.name == "dfb":
            u_net = policy.net(z)[0]
            lower, top = policy._penalties(x)
            A, b = policy.hocbf.rows(policy.hocbf.terms(x, lower), top)
            A = A.expand(*b.shape, A.shape[-1])
            return *graph_qp(None, -u_net, A, b), _solvable(None, -u_net, A, b)
        u = policy.act(x, z).u
        ones = torch.ones_like(u[:, 0], dtype=torch.bool)
        return u, ones, ones

    @staticmethod
    def _abnet(net: Any, x: Tensor, z: Tensor,
               z_heads: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The heads of :class:`abnet.nn.ABNet` (eqs. 7-8) with :func:`graph_qp`.

        ``z`` ``(B, d)`` is what the lower-order branch reads, ``z_heads`` ``(h, B, d)`` each
        head's input (the policy's ``head_inputs``).

        Returns:
            ``u_heads (h, B, q)``, ``feasible (B,)`` (every head's QP feasible) and
            ``solvable (B,)`` (every head's QP one that ``solve_qp`` accepts).
        """
        from ..nn._abnet import _tril_from_vector

        q, nc, h = net.control_dim, net.num_constraints, net.heads
        out = net.trunk(z_heads)  # (h, B, q + J [+ q(q+1)/2])
        u_ref = out[..., :q]
        top = net._penalty_map(out[..., q:q + nc])
        if net.learn_H:
            ltri = _tril_from_vector(out[..., q + nc:], q)
            eye = torch.eye(q, dtype=out.dtype, device=out.device)
            H = ltri @ ltri.transpose(-1, -2) + net.h_eps * eye
            F = -(H @ u_ref.unsqueeze(-1)).squeeze(-1)
        else:
            H, F = None, -u_ref
        lower = SafePolicyGraph._lower(net, z)
        x_terms = x if lower is None or lower.dim() == 3 else x.expand(h, -1, -1)
        A, b = net.hocbf.rows(net.hocbf.terms(x_terms, lower), top)  # b (h, B, m)
        batch = b.shape[1]
        A = A.expand(h, batch, *A.shape[-2:]).reshape(h * batch, *A.shape[-2:])
        qp = (None if H is None else H.reshape(h * batch, q, q), F.reshape(h * batch, q), A,
              b.reshape(h * batch, -1))
        u_flat, ok = graph_qp(*qp)
        solvable = _solvable(*qp).reshape(h, batch).all(0)
        return u_flat.reshape(h, batch, q), ok.reshape(h, batch).all(0), solvable

    @staticmethod
    def _lower(net: Any, z: Tensor) -> Tensor | None:
        """``net.lower_penalties(z)`` with per-branch inputs (ONNX MatMul, no einsum)."""
        branch = net.lower_branch
        if branch is None:
            return None
        source = z.new_ones(z.shape[-2], 1) if net.constant_lower else z
        if source.dim() == 2:
            source = source.expand(branch.heads, *source.shape)
        pen = net._lower_of(source)  # (branches, B, J, M_low)
        if net.lower != "shared":
            return pen
        return pen[0] if branch.heads == 1 else pen.mean(dim=0)


def _solvable(H: Tensor | None, F: Tensor, A: Tensor, b: Tensor) -> Tensor:
    """``(N,)`` bool: the QPs ``(H, F, A, b)`` that :func:`abnet.qp.solve_qp` accepts.

    ``solve_qp`` refuses a whole batch with a ValueError where one of its QPs has ``H``,
    ``F``, ``A`` or ``b`` not finite, a ``|b_j|`` beyond the float64 range of its row's
    scale (its exact rescaling cannot be formed), or an ``H`` that is not positive definite
    to float64 accuracy (:func:`_positive_definite`); the graphs give those samples the
    fallback instead (masks, so each sample is judged on its own).

    Args:
        H: ``(N, q, q)`` or None (identity).
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.
    """
    f64 = torch.float64
    A64 = A.to(f64)
    # solve_qp's rescaling divides b_j by the power of two at or below max|a_j| (1 for a
    # zero row): the exponent from log2, corrected where log2 rounded up to the next power
    rows = A64.abs().amax(-1)
    scale = torch.pow(2.0, torch.floor(torch.log2(rows)).clamp(-1074, 1023))
    scale = torch.where(scale > rows, scale / 2, scale)
    values = [F.to(f64), A64.flatten(1), b.to(f64) / torch.where(rows > 0, scale, 1.0)]
    if H is not None:
        values.append(H.to(f64).flatten(1))
    ok = torch.isfinite(torch.cat(values, -1)).all(-1)  # (one test of every value)
    return ok if H is None else ok & _positive_definite(H.to(f64))


def _positive_definite(H: Tensor) -> Tensor:
    """``(N,)`` bool: ``H (N, q, q)`` is positive definite to float64 accuracy (solve_qp's test).

    ``H`` is float64 and symmetric. Positive definite (``h_00 > 0`` and ``det > 0`` for
    ``q = 2``, positive pivots otherwise), and not numerically singular: ``solve_qp`` refuses
    an ``H`` whose ``max|H| max|H⁻¹|`` exceeds ``EXPLICIT_MAX_COND`` and whose estimate of
    ``cond(D H D)``, ``max|D H D| max|(D H D)⁻¹|`` with ``D = diag(H)^-1/2``, exceeds
    ``SINGULAR_COND``. Both tests are scale-free, so ``H`` is first divided by ``max|H|``
    (no product overflows); where the division's rounding could flip the sign of a pivot,
    ``H`` is singular to rounding and the second test refuses it.
    """
    from ..qp._solve import SINGULAR_COND

    H = H / H.abs().amax((-2, -1), keepdim=True)  # (H = 0: NaN, refused as solve_qp does)
    if H.shape[-1] == 2:
        h00, h11 = H[:, 0, 0], H[:, 1, 1]
        det = h00 * h11 - H[:, 0, 1] * H[:, 1, 0]
        # the estimate is h00 h11 / det for q = 2; above SINGULAR_COND, max|H⁻¹| = 1 / det
        # exceeds EXPLICIT_MAX_COND too (max|H| = 1)
        return (h00 > 0) & (det > 0) & (det * SINGULAR_COND >= h00 * h11)
    from ..qp._check import EXPLICIT_MAX_COND
    from ..qp._graph import _cholesky, _cholesky_solve

    factor, ratio = _cholesky(H)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device).expand_as(H)
    H_inv = _cholesky_solve(factor, eye)
    d = H.diagonal(dim1=-2, dim2=-1).rsqrt()
    outer = d[:, :, None] * d[:, None, :]
    cond = ((H * outer).abs().flatten(1).amax(-1)
            * (H_inv / outer).abs().flatten(1).amax(-1))
    ill = H_inv.abs().flatten(1).amax(-1) > EXPLICIT_MAX_COND
    return (ratio > 0) & ~(ill & ~(cond <= SINGULAR_COND))


# ------------------------------------------------------------------------------ export
def _load_source(source: Any) -> Any:
    """A TrainedPolicy from a checkpoint path or as given; driving checkpoints refused."""
    if not isinstance(source, (str, os.PathLike)):
        if not all(hasattr(source, a) for a in ("policy", "task", "stats")):
            raise TypeError(f"source must be a checkpoint path or an abnet.train.TrainedPolicy, "
                            f"got {type(source).__name__}")
        return source
    from ..checkpoint import load_checkpoint
    state = load_checkpoint(source)
    if dict(state.get("metadata", {})).get("task") == "driving":
        raise ValueError(f"the checkpoint at {source} is a driving model: exporting driving "
                         "models (camera input, per-run road HOCBF) is not supported yet; "
                         "export a robot2d or manipulator checkpoint")
    return load_policy(source)


def _check_states(trained: Any, count: int, seed: int) -> tuple[Tensor, Tensor]:
    """``count`` states and goals around the training data: mean ± 3 std of each input."""
    env = trained.task.make_env()
    n = env.state_dim
    gen = torch.Generator().manual_seed(seed)
    mean, std = trained.stats.mean, trained.stats.std
    raw = mean + std * (6 * torch.rand(count, mean.shape[0], generator=gen,
                                       dtype=torch.float64) - 3)
    return raw[:, :n].contiguous(), raw[:, n:].contiguous()


def _run_file(path: Path, fmt: str | None, state: Tensor,
              goal: Tensor) -> tuple[Tensor, Tensor]:
    runner = load_exported(path, format=fmt)
    return runner(state, goal)


def _is_aoti_package(path: Path) -> bool:
    """Whether a ``.pt2`` file holds AOTInductor's compiled code (not just a program)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any("/aotinductor/" in f"/{name}" for name in archive.namelist())
    except zipfile.BadZipFile:
        return False


RECORD_NAME = "abnet.json"  # the record's name in a .pt2 archive's extra/ folder, or ONNX key
_RECORD_KEY = "abnet"


def _record(fmt: str, dtype: torch.dtype, kind: str, model: str, sizes: dict[str, int]) -> str:
    """The abnet record of an exported file (JSON): format, dtype, kind, inputs and sizes."""
    from .._version import __version__

    return json.dumps({"format": fmt, "dtype": str(dtype).removeprefix("torch."), "kind": kind,
                       "model": model, "inputs": list(KINDS[kind][0]), **sizes,
                       "abnet_version": __version__}, sort_keys=True)


def _aoti_metadata(dtype: torch.dtype, kind: str, sizes: dict[str, int]) -> dict[str, str]:
    """The metadata of an AOTInductor package: what :func:`load_exported` and C++ read."""
    return {"abnet.dtype": str(dtype).removeprefix("torch."), "abnet.kind": kind,
            **{f"abnet.{key}": str(sizes[key]) for key in KINDS[kind][1]}}


def _kind(path: Path, record: dict[str, Any] | None, names: Any) -> str:
    """The kind of an exported file: its record's, else the one its input names belong to."""
    if record is not None:
        kind = record.get("kind", "policy")  # (records from before filters: policies)
        if kind not in KINDS:
            raise ValueError(f"{path}: its abnet record names the kind {kind!r}, not one of "
                             f"{', '.join(KINDS)}; refused")
        return kind
    return "filter" if tuple(names) == FILTER_INPUT_NAMES else "policy"


_ZIP_MAGIC = b"PK\x03\x04"  # how a .pt2 archive (a zip file) begins
_ONNX_GRAPH, _ONNX_METADATA = 7, 14  # ModelProto's field numbers of graph, metadata_props
DIGEST_KEY = "onnx_sha256"  # the record's checksum of an ONNX model (the file without it)


def _damaged(path: Path, why: str) -> ValueError:
    return ValueError(f"{path} is damaged ({why}): it is not the file abnet export wrote; "
                      "export it again")


def _read_record(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """The abnet record of ``path`` (None: the file has none), read without running it.

    The file's integrity is checked on the way: a ``.pt2`` archive's members against their
    CRCs, an ONNX model against the checksum in its record (:data:`DIGEST_KEY`; records of
    files from before it have none). A damaged file raises a ValueError naming it.

    Returns:
        ``(record, unreadable)``: ``unreadable`` says why the file is neither a ``.pt2``
        archive nor an ONNX model (None where it is one).
    """
    with open(path, "rb") as handle:
        zipped = handle.read(len(_ZIP_MAGIC)) == _ZIP_MAGIC
    rest = None  # (an ONNX model's bytes without its record)
    if zipped or zipfile.is_zipfile(path):
        text = _archive_record(path)
    else:
        data = path.read_bytes()
        try:
            text, rest = _onnx_record(data)
        except ValueError as err:
            return None, str(err)
    if text is None:
        return None, None
    try:
        record = json.loads(text)
    except ValueError:
        record = None
    if not isinstance(record, dict):
        raise _damaged(path, "its abnet record is not a JSON object")
    digest = record.get(DIGEST_KEY)
    if rest is not None and digest is not None and hashlib.sha256(rest).hexdigest() != digest:
        raise _damaged(path, "its ONNX model does not match the checksum in its abnet record")
    return record, None


def _archive_record(path: Path) -> str | None:
    """The record's text in a ``.pt2`` archive (None: none), its members checked (CRC)."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            names = [n for n in archive.namelist()
                     if n.count("/") == 2 and n.endswith(f"/extra/{RECORD_NAME}")]
            text = archive.read(names[0]).decode() if bad is None and len(names) == 1 else None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error) as err:
        raise _damaged(path, f"its .pt2 archive cannot be read: {_first_line(err)}") from None
    if bad is not None:
        raise _damaged(path, f"its .pt2 archive's member {bad} fails its CRC check")
    return text


def _onnx_record(data: bytes) -> tuple[str | None, bytes]:
    """The record's text in an ONNX model's bytes (None: none) and the bytes without it.

    Reads the protobuf fields of the ``ModelProto`` (not the graph inside); a ValueError
    says why ``data`` is not an ONNX model (e.g. one cut short).
    """
    fields = _protobuf_fields(data)
    if not any(number == _ONNX_GRAPH and wire == 2 for number, wire, *_ in fields):
        raise ValueError("no ONNX graph in it")
    for number, wire, start, payload, end in fields:
        if number != _ONNX_METADATA or wire != 2:
            continue
        entry = {n: data[payload + p:payload + e]  # StringStringEntryProto: key 1, value 2
                 for n, w, _, p, e in _protobuf_fields(data[payload:end]) if w == 2}
        if entry.get(1) == _RECORD_KEY.encode():
            return entry.get(2, b"").decode("utf-8", "replace"), data[:start] + data[end:]
    return None, data


def _protobuf_fields(data: bytes) -> list[tuple[int, int, int, int, int]]:
    """``(number, wire type, start, payload start, end)`` of each field of a protobuf message.

    A ValueError where ``data`` is not one (a field cut short, an unknown wire type).
    """
    fields = []
    pos = 0
    while pos < len(data):
        start = pos
        tag, pos = _varint(data, pos)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise ValueError(f"field number 0 at byte {start}")
        payload = pos
        if wire == 0:
            pos = _varint(data, pos)[1]
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
        elif wire == 2:
            length, payload = _varint(data, pos)
            pos = payload + length
        else:
            raise ValueError(f"wire type {wire} at byte {start}")
        if pos > len(data):
            raise ValueError(f"field {number} at byte {start} runs past the end "
                             f"({len(data)} bytes): cut short")
        fields.append((number, wire, start, payload, pos))
    return fields


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    """The protobuf varint at ``data[pos:]`` and the position after it."""
    value = shift = 0
    while pos < len(data) and shift < 64:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, pos
    raise ValueError(f"a number cut short at byte {pos}")


def _format_from_record(path: Path) -> tuple[str, dict[str, Any]]:
    """The format named by the file's abnet record, and the record; checked with the content."""
    record, unreadable = _read_record(path)
    if unreadable is not None:
        raise ValueError(f"{path} is damaged, or is not a file abnet export writes: it is "
                         f"neither a .pt2 archive nor an ONNX model ({unreadable}); export it "
                         "again")
    fmt = None if record is None else record.get("format")
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"{path} has no abnet export record (not written by abnet export, or "
                         "by an older abnet): pass format= (onnx, pt2 or aoti) explicitly if "
                         "you trust the file")
    archive = zipfile.is_zipfile(path)
    compiled = archive and _is_aoti_package(path)
    agrees = {"onnx": not archive, "pt2": archive and not compiled, "aoti": compiled}[fmt]
    if not agrees:
        found = "an AOTInductor package" if compiled else (
            "a torch.export archive" if archive else "not a .pt2 archive")
        raise ValueError(f"{path}: its abnet record says format {fmt!r} but the file is "
                         f"{found}; refused (pass format= explicitly if you trust the file)")
    return fmt, record


def load_exported(path: str | os.PathLike[str], *, format: str | None = None) -> Any:
    """A callable running an exported file: ``(state, goal)`` or ``(x, u_nom) -> (u, feasible)``.

    A policy file (:func:`export_policy`) takes ``(state, goal)``, a safety-filter file
    (:func:`abnet.export.export_filter`) ``(x, u_nom)``: the file's abnet record says which
    (without a record, the program's input names). ``pt2`` files run with
    ``torch.export.load``, ``aoti`` packages with ``torch._inductor.aoti_load_package``
    (native code, in this process), ``.onnx`` files with ONNX Runtime (``pip install
    abnet[export]``). Inputs and outputs are tensors; an ``aoti`` package takes them in the
    dtype it was exported with (checked, with the shapes). A sample whose inputs are not
    finite, or whose QP eager PyTorch refuses, gets the fallback control and
    ``feasible = False`` (in the graph).

    The file is checked before it is loaded: a truncated or corrupted file (a ``.pt2``
    archive whose members fail their CRCs, an ONNX model that is cut short or does not
    match the checksum of its record) is refused as damaged, ``format=`` or not.

    The callable is for inference: its outputs carry no gradients (the exported graph has
    no backward pass; inputs that require grad are detached). Train with the library.

    Args:
        path: the file written by :func:`export_policy` or :func:`abnet.export.export_filter`.
        format: ``"onnx"``, ``"pt2"`` or ``"aoti"``; default: the format named by the file's
            abnet record (which must agree with the content). Native code (``aoti``) is
            loaded only when the record or this argument says ``aoti``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown format, a damaged file, a file without an abnet record (or
            whose record disagrees with the content) and no explicit ``format``, or an
            AOTInductor package without the metadata ``abnet export`` writes (its dtype and
            input sizes).
        ImportError: ONNX Runtime is not installed (ONNX files).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no exported policy or filter at {path}")
    if format is not None and format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    if format is not None:
        _read_record(path)  # (a damaged file raises; others go to the runtime of format)
        fmt, record = format, None
    else:
        fmt, record = _format_from_record(path)
    if fmt == "aoti":
        from torch._inductor import aoti_load_package

        try:
            compiled = aoti_load_package(str(path))
            meta = dict(compiled.get_metadata())
        except Exception as err:  # torch's errors for a package without (loadable) code
            raise ValueError(f"{path} is not a loadable AOTInductor package: it is damaged "
                             f"or holds no compiled code ({type(err).__name__}: "
                             f"{_first_line(err)})") from None
        kind = str(meta.get("abnet.kind", "policy"))  # (packages before filters: policies)
        names, keys = KINDS.get(kind, KINDS["policy"])
        dtype = getattr(torch, str(meta.get("abnet.dtype", "")), None)
        sizes = [str(meta.get(f"abnet.{key}", "")) for key in keys]
        if (kind not in KINDS or not isinstance(dtype, torch.dtype)
                or not all(v.isdigit() for v in sizes)):
            raise ValueError(f"{path} is an AOTInductor package without abnet's metadata "
                             f"(abnet.dtype, abnet.{keys[0]}, abnet.{keys[1]}): not written by "
                             "abnet export")
        dims = int(sizes[0]), int(sizes[1])
        if record is not None and ((_kind(path, record, ()), record.get("dtype"),
                                    record.get(keys[0]), record.get(keys[1]))
                                   != (kind, meta["abnet.dtype"], *dims)):
            raise ValueError(f"{path}: its abnet record ({record.get('kind', 'policy')}, "
                             f"{record.get('dtype')}, {keys[0]} {record.get(keys[0])}, "
                             f"{keys[1]} {record.get(keys[1])}) disagrees with the compiled "
                             f"code's metadata ({kind}, {meta['abnet.dtype']}, {dims[0]}, "
                             f"{dims[1]}); refused")

        def run_aoti(first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
            u, feasible = compiled(first, second)
            return u, feasible

        return _checked(run_aoti, path, dtype, dims, names)
    if fmt == "pt2":
        try:
            program = torch.export.load(str(path))
        except Exception as err:  # torch's errors for a damaged or foreign archive
            raise ValueError(f"{path} is not a readable torch.export program: it is damaged "
                             f"or is not one ({type(err).__name__}: {_first_line(err)})"
                             ) from None
        user = program.graph_signature.user_inputs
        inputs = {n.name: n.meta.get("val") for n in program.graph.nodes
                  if n.op == "placeholder" and n.name in user}
        kind = _kind(path, record, user)
        names = KINDS[kind][0]
        dtype, dims = _program_inputs(path, [(name, getattr(inputs.get(name), "dtype", None),
                                              getattr(inputs.get(name), "shape", ()))
                                             for name in names], record, kind)
        module = program.module()

        def run_pt2(first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
            with torch.no_grad():
                return module(first, second)

        return _checked(run_pt2, path, dtype, dims, names)
    try:
        import onnxruntime as ort
    except ImportError as err:
        raise ImportError("running ONNX files needs onnxruntime: pip install "
                          "'abnet[export]'") from err
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as err:  # ONNX Runtime's parse errors: not an ONNX model
        raise ValueError(f"{path} is not a readable ONNX model: it is damaged or is not one "
                         f"({type(err).__name__}: {_first_line(err)})") from None
    onnx_types = {"tensor(double)": torch.float64, "tensor(float)": torch.float32}
    given = {i.name: i for i in session.get_inputs()}
    kind = _kind(path, record, given)
    names = KINDS[kind][0]
    dtype, dims = _program_inputs(
        path, [(name, onnx_types.get(getattr(given.get(name), "type", "")),
                getattr(given.get(name), "shape", ())) for name in names], record, kind)

    def run_onnx(first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
        u, ok = session.run(list(OUTPUT_NAMES), {names[0]: first.cpu().numpy(),
                                                 names[1]: second.cpu().numpy()})
        return torch.from_numpy(u), torch.from_numpy(ok)

    return _checked(run_onnx, path, dtype, dims, names)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0][:200] if text else "no message"


# how the inputs of each kind are named in messages: "(B, n) state and (B, g) goal"
_SHAPES = {"policy": ("n", "g"), "filter": ("n", "q")}


def _program_inputs(path: Path, inputs: list[tuple[str, Any, Any]],
                    record: dict[str, Any] | None,
                    kind: str = "policy") -> tuple[torch.dtype, tuple[int, int]]:
    """The dtype and the sizes of an exported program's two inputs.

    ``inputs``: ``(name, dtype, shape)`` of its inputs of ``kind`` (``state`` and ``goal``,
    or ``x`` and ``u_nom``) as the program declares them. A program without these two
    ``(B, size)`` inputs of one float dtype, or whose abnet record names other sizes or
    another dtype, is refused (ValueError).
    """
    (first, second), keys = KINDS[kind]
    letters = _SHAPES[kind]
    dtypes = {dtype for _, dtype, _ in inputs}
    sizes = [shape[1] if len(shape) == 2 else None for _, _, shape in inputs]
    if (len(dtypes) != 1 or None in dtypes or not all(isinstance(n, int) for n in sizes)):
        raise ValueError(f"{path}: its inputs are not the (B, {letters[0]}) {first} and "
                         f"(B, {letters[1]}) {second} of one float dtype that abnet export "
                         f"writes ({inputs}); refused")
    dtype, dims = dtypes.pop(), (int(sizes[0]), int(sizes[1]))
    if record is not None:
        said = (record.get("dtype"), record.get(keys[0]), record.get(keys[1]))
        found = (str(dtype).removeprefix("torch."), *dims)
        if said != found:
            raise ValueError(f"{path}: its abnet record (dtype, {keys[0]}, {keys[1]}) = {said} "
                             f"disagrees with the program's inputs {found}; refused")
    return dtype, dims


def _checked(run: Any, path: Path, dtype: torch.dtype, dims: tuple[int, int],
             names: tuple[str, str] = INPUT_NAMES) -> Any:
    """``run(first, second)`` behind the checks of its inputs' type, dtype and shapes.

    ``names``: the inputs' names in messages (``state``, ``goal`` or ``x``, ``u_nom``). A
    batch of zero samples returns empty outputs (the program is run on one zero sample
    and sliced: exported graphs need not support an empty batch). Inputs are detached: a
    file gives no gradients.
    """
    def run_exported(first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
        for name, value, dim in zip(names, (first, second), dims, strict=True):
            if not isinstance(value, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor of shape (B, {dim}) and dtype "
                                f"{dtype}, got {type(value).__name__}")
            if value.dtype != dtype or value.ndim != 2 or value.shape[1] != dim:
                raise ValueError(f"{name} must be a (B, {dim}) {dtype} tensor for {path.name}, "
                                 f"got {tuple(value.shape)} {value.dtype}")
        if first.shape[0] != second.shape[0]:
            raise ValueError(f"{names[0]} and {names[1]} must have the same batch, got "
                             f"{first.shape[0]} and {second.shape[0]}")
        if first.shape[0] == 0:
            u, feasible = run(first.new_zeros(1, dims[0]), second.new_zeros(1, dims[1]))
            return u[:0], feasible[:0]
        # (no backward pass through a file: inputs that require grad are read as values)
        return run(first.detach().contiguous(), second.detach().contiguous())

    return run_exported


def export_policy(
    source: Any,
    out: str | os.PathLike[str],
    *,
    format: str = "onnx",
    dtype: torch.dtype = torch.float64,
    check: int = 1000,
    seed: int = 0,
    device: str | torch.device | None = None,
) -> tuple[Path, ExportInfo]:
    """Write a trained robot-task policy as one graph (``torch.export``, AOTInductor or ONNX).

    The graph has inputs ``state (B, n)`` and ``goal (B, g)`` with a dynamic batch ``B``, and
    outputs ``u (B, q)`` (the applied control, raw units) and ``feasible (B,)`` (every QP of
    the sample feasible). After writing, the file is run at ``check`` states drawn around the
    training data (mean ± 3 std of each input) and compared with :func:`policy_control`.

    A sample whose state or goal is not finite, or whose QP eager PyTorch refuses (see
    :class:`SafePolicyGraph`), gets ``feasible = False`` and the fallback control ``u = 0``
    inside the graph. The file carries an abnet record (format, dtype, sizes, abnet version;
    for ONNX a checksum of the model) that :func:`load_exported` reads. It is written to a
    temporary file beside ``out``, checked, then renamed over ``out``: a failed check, an
    exception or an interruption during the write leaves the previous ``out`` unchanged and
    no file of the export beside it. While writing, the lock ``.NAME.lock`` beside ``out``
    is held (``flock``; a second export to ``out`` is refused); it is removed when the
    export ends, however it ends.

    Args:
        source: a checkpoint file or folder written by :func:`abnet.train.train`, or a
            :class:`abnet.train.TrainedPolicy`.
        out: the file to write: ``.onnx`` for ``onnx``, ``.pt2`` for ``pt2`` and ``aoti``.
        format: ``"onnx"`` (needs the ``onnx`` and ``onnxscript`` packages), ``"pt2"`` (the
            ``torch.export`` program) or ``"aoti"`` (that program compiled by AOTInductor
            into native code: needs torch >= 2.6 and a C++ compiler, takes about a minute).
        dtype: ``torch.float64`` or ``torch.float32``: dtype of the graph's inputs, weights
            and ``u`` (its QPs compute in float64 either way).
        check: number of states for the check (0: none).
        seed: seeds the check states.
        device: where the program is traced and later runs (its inputs must be there):
            ``None`` or ``"cpu"`` (a control loop's usual place), ``"cuda"``, ``"cuda:N"``
            or ``"auto"`` (see :func:`abnet._device.resolve_device`); ``onnx`` files are
            written from the CPU only (they run with ONNX Runtime's CPU provider). The
            policy is copied there, whatever device ``source`` is on.

    Returns:
        ``(path, info)``: the written file and an :class:`ExportInfo`.

    Raises:
        FileNotFoundError: no checkpoint at ``source``.
        ValueError: an unknown format, an ``out`` whose extension is not the format's, a
            driving checkpoint, a model that cannot be exported, an exported file whose
            controls differ from PyTorch's by more than ``1e-6`` (float64) or whose flags
            differ, ``out`` being the input checkpoint, ``out`` locked by another export (or
            its lock file a symbolic link), or the file could not be written (e.g. a full
            disk).
        ImportError: ONNX export without the ``onnx`` / ``onnxscript`` packages, or
            ``aoti`` with a torch that has no AOTInductor packages.
        RuntimeError: AOTInductor could not compile the program (e.g. no C++ compiler).
    """
    path = Path(out)
    _refuse_input_as_output(source, path)
    device = _check_options(format, out, check, device)
    trained = _load_source(source)
    graph = SafePolicyGraph(trained, dtype).to(device)
    env = graph.env
    program = _trace(graph, (env.state_dim, env.goal_dim), INPUT_NAMES, dtype, device)
    sizes = {"state_dim": env.state_dim, "goal_dim": env.goal_dim,
             "control_dim": env.control_dim}

    def reference() -> tuple[tuple[Tensor, Tensor], Tensor, Tensor]:
        state, goal = _check_states(trained, check, seed)
        state, goal = state.to(device, dtype), goal.to(device, dtype)
        ref_trained = copy.copy(trained)
        ref_trained.policy = graph.policy
        u_ref, info = policy_control(ref_trained, state, goal, return_info=True)
        return (state, goal), u_ref, info.feasible

    checked, max_error, mismatches = _write_checked(
        program, path, format, dtype, "policy", graph.name, sizes,
        reference if check > 0 else None, "policy differs from PyTorch")
    info_out = ExportInfo(path=path, format=format, model=graph.name,
                          dtype=str(dtype).removeprefix("torch."), checked=checked,
                          max_error=max_error, flag_mismatches=mismatches)
    return path, info_out


def _check_options(format: str, out: str | os.PathLike[str], check: int,
                   device: str | torch.device | None) -> torch.device:
    """The checks of an export's options before any work; returns the resolved device."""
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    check_suffix(format, out)
    if format == "aoti" and torch.__version__ < (2, 6):
        raise ImportError(f"the aoti format needs torch >= 2.6 (this is {torch.__version__})")
    if isinstance(check, bool) or not isinstance(check, int) or check < 0:
        raise ValueError(f"check must be a nonnegative int, got {check!r}")
    from .._device import resolve_device

    resolved = resolve_device(device)
    if format == "onnx" and resolved.type != "cpu":
        raise ValueError(f"the onnx format is written from the CPU (ONNX Runtime's CPU "
                         f"provider runs it), got device {resolved}; use device cpu, or the "
                         "pt2 / aoti format on CUDA")
    return resolved


# each format's file name extension, and what its files are called in messages
SUFFIXES = {"onnx": (".onnx", "an ONNX model"), "pt2": (".pt2", "a torch.export program"),
            "aoti": (".pt2", "an AOTInductor package")}


def check_suffix(format: str, out: str | os.PathLike[str], *,
                 names: tuple[str, str] = ("format", "out")) -> None:
    """Refuse an ``out`` whose extension is not the one of ``format`` (``.onnx``, ``.pt2``).

    ``names``: how the message names the two (``("--format", "--out")`` for the command).
    """
    ext, what = SUFFIXES[format]
    suffix = Path(out).suffix
    if suffix == ext:
        return
    fits = [name for name, (other, _) in SUFFIXES.items() if other == suffix]
    hint = f", or export with {names[0]} {' or '.join(fits)}" if fits else ""
    raise ValueError(f"{names[1]} {out} does not match {names[0]} {format}: the file name of "
                     f"{what} must end in {ext}, got {suffix or 'no extension'} (name it "
                     f"{Path(out).with_suffix(ext).name}{hint})")


def _trace(graph: nn.Module, dims: tuple[int, int], names: tuple[str, str],
           dtype: torch.dtype, device: torch.device) -> Any:
    """The ``torch.export`` program of ``graph`` with two ``(B, dim)`` inputs, B dynamic."""
    example = tuple(torch.zeros(2, dim, dtype=dtype, device=device) for dim in dims)
    batch = torch.export.Dim("batch", min=1)
    shapes = {name: {0: batch} for name in names}
    return torch.export.export(graph, example, dynamic_shapes=shapes, strict=False)


def _write_checked(program: Any, path: Path, format: str, dtype: torch.dtype, kind: str,
                   model: str, sizes: dict[str, int], reference: Any,
                   differs: str) -> tuple[int, float, int]:
    """Write ``program`` to ``path`` through a checked temporary file beside it.

    The file of ``kind`` (``"policy"`` or ``"filter"``) gets the abnet record of ``model``
    and ``sizes`` (see :func:`_record`). It is written under ``path``'s lock, run at the
    inputs of ``reference()`` and compared with its ``(inputs, u, feasible)`` (no check
    where ``reference`` is None, or for ONNX without ONNX Runtime), then renamed over
    ``path``; any failure, an interruption included, removes the temporary file and leaves
    ``path`` as it was. ``differs`` words a failed check (``"policy differs from PyTorch"``).

    Returns:
        ``(checked, max_error, flag_mismatches)`` as in :class:`ExportInfo`.
    """
    if format == "onnx":
        for module in ("onnx", "onnxscript"):
            try:
                __import__(module)
            except ImportError as err:
                raise ImportError(f"ONNX export needs the {module} package: pip install "
                                  "'abnet[export]'") from err
    record = _record(format, dtype, kind, model, sizes)
    check_output_folder(path.parent, f"out {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with _output_lock(path):
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}",
                                    dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        try:
            try:
                os.chmod(tmp, 0o666 & ~_umask())
                _write(program, tmp, format, record, _aoti_metadata(dtype, kind, sizes),
                       KINDS[kind][0])
            except OSError as err:
                raise ValueError(f"could not write {path}: {err.strerror or err}"
                                 f"{' (disk full)' if err.errno == errno.ENOSPC else ''}; "
                                 "the file there, if any, is unchanged") from err
            checked, max_error, mismatches = 0, math.nan, 0
            if reference is not None and not (format == "onnx" and not _has_onnxruntime()):
                (first, second), u_ref, ok_ref = reference()
                u_file, ok_file = _run_file(tmp, None, first, second)  # format from the record
                max_error = float((u_file.to(torch.float64) - u_ref.to(torch.float64)).abs()
                                  .max())
                mismatches = int((ok_file != ok_ref).sum())
                checked = first.shape[0]
                limit = 1e-6 if dtype == torch.float64 else 1e-3
                if not max_error <= limit or mismatches:
                    raise ValueError(f"the exported {format} {differs} at {checked} check "
                                     f"states: max |du| = {max_error:.3g} (limit {limit:g}), "
                                     f"{mismatches} feasibility flags differ; {path} was not "
                                     "written")
            os.replace(tmp, path)
        except BaseException:  # any failure, Ctrl-C included: the old file stays
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
    return checked, max_error, mismatches


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _write(program: Any, tmp: Path, format: str, record: str, metadata: dict[str, str],
           names: tuple[str, str]) -> None:
    """Write ``program`` in ``format`` with its abnet record to ``tmp``.

    ``metadata``: an AOTInductor package's (:func:`_aoti_metadata`); ``names``: the inputs'
    names in an ONNX model.
    """
    if format == "pt2":
        torch.export.save(program, str(tmp), extra_files={RECORD_NAME: record})
    elif format == "aoti":
        from torch._inductor import aoti_compile_and_package

        try:
            aoti_compile_and_package(program, package_path=str(tmp),
                                     inductor_configs={"aot_inductor.metadata": metadata})
        except OSError:
            raise
        except Exception as err:  # the compiler's own errors are many and torch-internal
            raise RuntimeError(f"AOTInductor could not compile the program: {err} (it needs a "
                               "C++ compiler, g++ or clang++, on PATH)") from err
        with zipfile.ZipFile(tmp, "a") as archive:  # the record beside torch's extra/ files
            roots = {n.split("/", 1)[0] for n in archive.namelist() if "/" in n}
            root = roots.pop() if len(roots) == 1 else "archive"
            archive.writestr(f"{root}/extra/{RECORD_NAME}", record)
    else:
        import warnings

        import onnx

        with warnings.catch_warnings():  # torch's own deprecation notices of its exporter
            warnings.simplefilter("ignore")
            # ONNX Runtime has no float64 Softplus (the learned H's diagonal): plain ops
            program = program.run_decompositions({torch.ops.aten.softplus.default: _softplus})
            onnx_program = torch.onnx.export(
                program, input_names=list(names), output_names=list(OUTPUT_NAMES),
                dynamo=True, verbose=False, optimize=True,
            )
        model = onnx_program.model_proto
        # the checksum of the model without the record, which load_exported verifies
        digest = hashlib.sha256(model.SerializeToString()).hexdigest()
        record = json.dumps({**json.loads(record), DIGEST_KEY: digest}, sort_keys=True)
        entry = model.metadata_props.add()
        entry.key, entry.value = _RECORD_KEY, record
        onnx.save(model, str(tmp))
    with open(tmp, "rb+") as handle:
        os.fsync(handle.fileno())


@contextlib.contextmanager
def _output_lock(path: Path) -> Any:
    """Hold the lock of an output file (``.NAME.lock`` beside it, ``flock``) while writing it.

    The lock file is opened without following a symbolic link, created with mode ``0o600``
    and removed, still held, when the writing ends (however it ends); a second export to the
    same file while the first holds the lock is refused. A lock taken on a lock file that
    its holder removed meanwhile locks nothing: the file at the name is opened again.
    """
    lock = path.with_name(f".{path.name}.lock")
    for _ in range(100):
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        except OSError as err:
            why = "it is a symbolic link" if err.errno == errno.ELOOP else err.strerror
            raise ValueError(f"cannot open the lock file {lock} of out {path}: {why}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held = os.fstat(fd)
            try:
                current = os.stat(lock, follow_symlinks=False)
            except FileNotFoundError:
                current = None
        except BaseException as err:
            os.close(fd)
            if isinstance(err, BlockingIOError):
                raise ValueError(f"out {path} is being written by another export (lock {lock} "
                                 "held); wait for it to finish or choose another file") from err
            raise
        if current is not None and os.path.samestat(held, current):
            break
        os.close(fd)  # (the holder removed it after we opened it: take the new one)
    else:  # pragma: no cover - a hundred exports ending one after another while we open
        raise ValueError(f"out {path} is being written by other exports (lock {lock} made "
                         "again and again); wait for them to finish or choose another file")
    try:
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):  # (unless someone removed it already)
            os.unlink(lock)
        os.close(fd)


def _refuse_input_as_output(source: Any, path: Path) -> None:
    """``out`` must not be the checkpoint being exported (file, or the one in the folder)."""
    if not isinstance(source, (str, os.PathLike)):
        return
    from ..checkpoint import CHECKPOINT_NAME

    src = Path(source)
    inputs = [src, src / CHECKPOINT_NAME] if src.is_dir() else [src]
    target = os.path.realpath(path)
    for item in inputs:
        same = os.path.realpath(item) == target
        if not same and item.exists() and path.exists():
            same = os.path.samefile(item, path)
        if same:
            raise ValueError(f"out {path} is the input checkpoint {item}: exporting over it "
                             "would destroy it; choose another file")


def _softplus(x: Tensor, beta: float = 1.0, threshold: float = 20.0) -> Tensor:
    """``torch.nn.functional.softplus`` from exp, log and polynomials (full relative accuracy).

    ``log(1 + e)`` loses the relative accuracy of small ``e = exp(βx)``; below ``1e-4`` the
    series ``e (1 - e/2 + e²/3)`` is used (relative error below ``3e-13``).
    """
    bx = x * beta
    e = torch.exp(bx.clamp(max=threshold))
    small = e * (1 - e * (0.5 - e / 3))
    log1p = torch.where(e < 1e-4, small, torch.log(1 + e))
    return torch.where(bx > threshold, x, log1p / beta)


def _has_onnxruntime() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True
