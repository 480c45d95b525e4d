"""``solve_qp``'s small-problem path: the explicit method for ``q <= 2`` as one C call each way.

A call of ``solve_qp`` on CPU tensors with ``q <= 2`` (``return_info=False``) first tries
:func:`solve`: the shape checks in Python, then one C function (``abnet_qp_fast`` in
``_native.c``) that reads the inputs in place (float32 or float64, broadcast leading
dimensions as batch strides), runs ``check_inputs``' value checks, inverts ``H`` and solves and
verifies every QP, and one more for the backward pass, wrapped in a single autograd node
(:class:`FastQP`). It computes what the general path (``check_inputs`` -> ``ExplicitQP`` with
``native``) computes, formula for formula, and declines, returning None, wherever that path
would do anything else: refuse an input (so the general path raises its own error), rescale
extreme magnitudes, meet a zero row, route an ill-conditioned ``H`` to the interior point, or
re-select a sample whose dual selection is not verified. The C code has then run for nothing
(microseconds) and the general path solves the problem from the start.

Where the C++ operator of :mod:`abnet.qp._op` is loaded (Linux, built on the first call that
needs a gradient) :func:`solve` hands the inputs to it after the type checks: the same checks,
C call and backward in C++ (:func:`solve_in_python` is the same path in Python, with the node
:class:`FastQP`; their numbers are equal bit for bit).

What the general path spends at batch 1 besides the arithmetic (about 0.3 ms forward and
backward): a ``Problem`` record, float64 copies, flattening views, the ``ExplicitQP`` node's
saved tensors and a dozen ATen operations, each dispatched; here a call allocates the output
and one buffer of saved values, and the backward pass one array per needed gradient.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.autograd import forward_ad

from . import _native, _op
from ._check import AUTO_MAX_M, ON_INFEASIBLE, first_derivatives_only

# Most rows the C path takes (its work arrays live on the stack).
MAX_M = 64
_F64, _F32 = torch.float64, torch.float32


def _limits(dtype: torch.dtype) -> Any:
    """The tolerances of ``abnet_qp_fast`` for inputs of ``dtype``, as a ctypes array."""
    import ctypes

    values = _op.limits(dtype)
    return (ctypes.c_double * len(values))(*values)


_LIMITS = {_F64: _limits(_F64), _F32: _limits(_F32)}


def _batch_stride(t: torch.Tensor, tail: int, batch: tuple[int, ...]) -> int | None:
    """Elements between consecutive samples of ``t`` flattened over ``batch``, or None.

    ``t`` has ``tail`` trailing dimensions, which must be contiguous; its leading ones
    broadcast to ``batch`` (stride 0 along a broadcast dimension). None where the broadcast
    batch is not one arithmetic progression of ``t``'s memory.
    """
    shape, strides = t.shape, t.stride()
    dims = len(shape)
    step = 1
    for k in range(dims - 1, dims - 1 - tail, -1):
        if shape[k] != 1 and strides[k] != step:
            return None
        step *= shape[k]
    lead = dims - tail
    flat = expect = None
    for k in range(1, len(batch) + 1):
        size = batch[-k]
        if size == 1:
            continue
        stride = strides[lead - k] if k <= lead and shape[lead - k] != 1 else 0
        if flat is None:
            flat = stride
        elif stride != expect:
            return None
        expect = stride * size
    return 0 if flat is None else flat


def _broadcast(shapes: list[torch.Size]) -> torch.Size | None:
    """The broadcast of ``shapes`` (as ``torch.broadcast_shapes``), or None where they clash."""
    dims = max(len(shape) for shape in shapes)
    out = [1] * dims
    for shape in shapes:
        for k, size in enumerate(shape, dims - len(shape)):
            if size != 1:
                if out[k] == 1:
                    out[k] = size
                elif out[k] != size:
                    return None
    return torch.Size(out)


_wrapped = torch._C._functorch.is_functorch_wrapped_tensor


def _eligible(t: torch.Tensor) -> bool:
    return (type(t) is torch.Tensor and t.is_cpu and t.layout is torch.strided and not _wrapped(t)
            and not t.is_neg())


def _needs_grad(H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
                ) -> bool:
    """Whether a call on these tensors builds an autograd node."""
    return torch.is_grad_enabled() and (F.requires_grad or A.requires_grad or b.requires_grad
                                        or (H is not None and H.requires_grad))


def _options(F: Any, A: Any, b: Any, method: object, on_infeasible: object) -> bool:
    return (method == "explicit" or method == "auto") and on_infeasible in ON_INFEASIBLE and (
        type(F) is torch.Tensor and type(A) is torch.Tensor and type(b) is torch.Tensor)


def _call(H: torch.Tensor | None, F: Any, A: Any, b: Any, method: object,
          on_infeasible: object) -> tuple[Any, ...] | None:
    """``(lib, n, m, q, lead, strides)`` of the C path for these inputs, or None (see solve)."""
    if not _options(F, A, b, method, on_infeasible):
        return None
    dtype = F.dtype
    if (dtype is not _F64 and dtype is not _F32) or A.dtype is not dtype or b.dtype is not dtype:
        return None
    if F.dim() < 1 or A.dim() < 2 or b.dim() < 1:
        return None
    q, m = F.shape[-1], A.shape[-2]
    if not (1 <= q <= 2 and 1 <= m <= MAX_M) or A.shape[-1] != q or b.shape[-1] != m:
        return None
    if method == "auto" and m > AUTO_MAX_M[q]:
        return None
    if H is not None and (type(H) is not torch.Tensor or H.dtype is not dtype or H.dim() < 2
                          or H.shape[-1] != q or H.shape[-2] != q):
        return None
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return None
    if not (_eligible(F) and _eligible(A) and _eligible(b) and (H is None or _eligible(H))):
        return None
    lib = _native.library()
    if lib is None:
        return None
    lead = F.shape[:-1]
    if A.shape[:-2] == lead and b.shape[:-1] == lead and (H is None or H.shape[:-2] == lead) \
            and F.is_contiguous() and A.is_contiguous() and b.is_contiguous() \
            and (H is None or H.is_contiguous()):
        strides = (q * q, q, m * q, m)  # (the common case: one batch, contiguous tensors)
    else:
        shapes = [F.shape[:-1], A.shape[:-2], b.shape[:-1]]
        if H is not None:
            shapes.append(H.shape[:-2])
        lead = _broadcast(shapes)
        if lead is None:
            return None
        strides = (0 if H is None else _batch_stride(H, 2, lead), _batch_stride(F, 1, lead),
                   _batch_stride(A, 2, lead), _batch_stride(b, 1, lead))
        if None in strides:
            return None
    return lib, lead.numel(), m, q, lead, strides


def solve(
    H: torch.Tensor | None, F: Any, A: Any, b: Any, method: object, on_infeasible: object
) -> torch.Tensor | None:
    """``solve_qp(H, F, A, b, method=..., on_infeasible=...)`` by the C path, or None.

    None where the inputs are not plain CPU float tensors with ``q <= 2``, ``1 <= m <=``
    :data:`MAX_M` and leading dimensions that broadcast to one strided batch, where
    ``method`` is not ``"auto"`` (choosing the explicit method) or ``"explicit"``, where the
    options are not valid, in traced or compiled code, inside a forward-mode AD level (the
    general path refuses tangents), without the C library, and where the C code declines the
    values (see the module docstring).
    """
    if forward_ad._current_level >= 0:  # (the C++ operator would drop a tangent unseen)
        return None
    if _options(F, A, b, method, on_infeasible) and (H is None or type(H) is torch.Tensor) \
            and not (torch.compiler.is_compiling() or torch.jit.is_tracing()) \
            and not (_wrapped(F) or _wrapped(A) or _wrapped(b) or (H is not None and _wrapped(H))):
        op = _op.operator(build=_needs_grad(H, F, A, b))
        if op is not None:  # the C++ operator: these checks, and everything below, in C++
            u, status = op(H, F, A, b, method == "auto")
            return u if status == 0 else None
    return solve_in_python(H, F, A, b, method, on_infeasible)


def solve_in_python(
    H: torch.Tensor | None, F: Any, A: Any, b: Any, method: object, on_infeasible: object
) -> torch.Tensor | None:
    """:func:`solve` without the C++ operator: the checks in Python, the node :class:`FastQP`."""
    call = _call(H, F, A, b, method, on_infeasible)
    if call is None:
        return None
    lib, n, m, q, lead, strides = call
    if _needs_grad(H, F, A, b):
        status: list[int] = []
        u = FastQP.apply(H, F, A, b, call, status)
        return u if status[0] == 0 else None
    return _forward(lib, n, m, q, lead, strides, H, F, A, b)


def _forward(lib: Any, n: int, m: int, q: int, lead: torch.Size, strides: tuple[int, ...],
             H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
             ) -> torch.Tensor | None:
    """The C call without an autograd node: ``u (*lead, q)``, or None where it declines."""
    dtype = F.dtype
    u = F.new_empty((*lead, q))  # (on F's device: CPU, whatever the default)
    status = lib.abnet_qp_fast(
        n, m, q, dtype is _F32, None if H is None else H.data_ptr(), strides[0],
        F.data_ptr(), strides[1], A.data_ptr(), strides[2], b.data_ptr(), strides[3],
        _LIMITS[dtype], u.data_ptr(), None,
    )
    return u if status == 0 else None


def _layout(H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
            ) -> tuple[Any, ...]:
    return tuple(None if t is None else (type(t), t.dtype, t.shape, t.stride())
                 for t in (H, F, A, b))


def solver_for(
    H: torch.Tensor | None, F: Any, A: Any, b: Any, method: object, on_infeasible: object
) -> Any:
    """:func:`solve` without gradients for inputs laid out as these, its checks made once.

    Returns None where :func:`solve` would not take these inputs; else ``run(H, F, A, b)``,
    which gives :func:`solve`'s ``u`` where its inputs have the same types, dtypes, shapes
    and strides as these (and are CPU tensors that need no gradient, outside a forward-mode AD
    level, with the C library on), and None otherwise or where the C code declines the values.
    For callers in eager mode (it does not look for a compiler or a trace).
    """
    call = _call(H, F, A, b, method, on_infeasible)
    if call is None:
        return None
    _, n, m, q, lead, strides = call
    layout = _layout(H, F, A, b)

    def run(H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
            ) -> torch.Tensor | None:
        if _layout(H, F, A, b) != layout or forward_ad._current_level >= 0 or not (
                _eligible(F) and _eligible(A) and _eligible(b) and (H is None or _eligible(H))):
            return None
        if _needs_grad(H, F, A, b):
            return None
        lib = _native.library()
        return None if lib is None else _forward(lib, n, m, q, lead, strides, H, F, A, b)

    return run


class FastQP(torch.autograd.Function):
    """The autograd node of :func:`solve`: one C call forward, one backward.

    ``forward(H, F, A, b, call, status) -> u`` appends the C code's status to the list
    ``status`` (the caller discards ``u`` unless it is 0); backward differentiates the KKT
    system of each sample's selected set exactly as ``ExplicitQP.backward`` (gradients of
    broadcast inputs summed over the batch); first derivatives only (see
    :func:`~abnet.qp._check.first_derivatives_only`).
    """

    @staticmethod
    def forward(  # noqa: D102
        ctx: Any, H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor,
        call: tuple, status: list[int],
    ) -> torch.Tensor:
        lib, n, m, q, lead, strides = call
        dtype = F.dtype
        u = F.new_empty((*lead, q))
        saved = F.new_empty(n * ((q * q if H is not None else 0) + q + 8), dtype=_F64)
        status.append(lib.abnet_qp_fast(
            n, m, q, dtype is _F32, None if H is None else H.data_ptr(), strides[0],
            F.data_ptr(), strides[1], A.data_ptr(), strides[2], b.data_ptr(), strides[3],
            _LIMITS[dtype], u.data_ptr(), saved.data_ptr(),
        ))
        ctx.save_for_backward(A, saved)
        ctx.inputs = (H, F, A, b)
        # gradient layouts: an input's own strides where it is contiguous
        ctx.call = call
        ctx.shapes = tuple(None if t is None else (t.shape, t.is_contiguous())
                           for t in (H, F, A, b))
        return u

    @staticmethod
    @first_derivatives_only
    def backward(ctx: Any, grad_u: torch.Tensor) -> tuple[Any, ...]:  # noqa: D102
        A, saved = ctx.saved_tensors
        lib, n, m, q, lead, strides = ctx.call
        need = ctx.needs_input_grad
        dtype = A.dtype
        if grad_u.dtype is not dtype:
            grad_u = grad_u.to(dtype)
        if not grad_u.is_contiguous():
            grad_u = grad_u.contiguous()
        grads: list[torch.Tensor | None] = [None] * 4
        args: list[int | None] = []
        for k, shape in enumerate(ctx.shapes):
            if need[k] and shape is not None:
                grad = grads[k] = A.new_empty(shape[0], dtype=_F64)
                stride = strides[k] if shape[1] else _batch_stride(grad, (2, 1, 2, 1)[k], lead)
                args += [grad.data_ptr(), stride, grad.numel()]
            else:
                args += [None, 0, 0]
        lib.abnet_qp_fast_backward(
            n, m, q, dtype is _F32, ctx.shapes[0] is not None, A.data_ptr(), strides[2],
            saved.data_ptr(), grad_u.data_ptr(), q, 1, *args,
        )
        if dtype is not _F64:
            grads = [None if t is None else t.to(dtype) for t in grads]
        return (*grads, None, None)
