"""The HOCBF terms of one state as a traced graph (``HOCBF(trace=True)``).

At batch 1 the autodiff of :meth:`HOCBF.terms` costs far more than its arithmetic: every
reverse-mode gradient builds an autograd graph and runs the engine, and every one of the
~100 small operations is dispatched from Python. With ``trace=True`` the first call for a
batch-1 shape (grad not needed) records the same computation, autodiff included, as a graph
of ATen operations (``make_fx``), checks it and hands it to the TorchScript interpreter
(``torch.jit.trace``, frozen: the parts that do not depend on the state folded);
later calls of that shape run the graph. The graph holds the same
operations in the same order, so its results equal the eager ones (the check at tracing
demands it bit for bit); the Lie derivatives are still those autodiff computes.

A traced graph replays the operations of the tracing call: f, g and b must be pure
functions of x (no branch on tensor values, no randomness, no constants read from outside
that change later), which is why tracing is opted into. A graph with a data-dependent or
random operation is refused at tracing, and that shape then runs eagerly.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

# Operations that make a graph depend on tensor values or on a random stream.
_REFUSED = ("_local_scalar_dense", "is_nonzero", "nonzero", "equal", "rand", "normal",
            "bernoulli", "uniform", "multinomial", "dropout", "exponential", "geometric",
            "cauchy", "log_normal", "random_")


# True while :func:`trace_args` records or checks a graph: traced paths met inside it (the
# HOCBF terms inside a traced ABNet step) run eagerly, so the outer graph holds their operations.
_ACTIVE = False


def usable(x: Tensor, pen: Tensor | None) -> bool:
    """Whether ``(x, pen)`` may run a traced graph: one CPU state, no gradient wanted.

    Checked first, before any shape is read (a symbolic size must not be specialised): not
    inside a compiler, an export or a trace, plain CPU tensors.
    """
    if _ACTIVE or torch.compiler.is_compiling() or torch.jit.is_tracing() \
            or torch.is_inference_mode_enabled():
        return False
    for t in (x, pen):
        if t is None:
            continue
        if type(t) is not torch.Tensor or not t.is_cpu or (
                torch.is_grad_enabled() and t.requires_grad) or \
                torch._C._functorch.is_functorch_wrapped_tensor(t):
            return False
    return x.shape[:-1].numel() == 1


def _same(a: Tensor, b: Tensor) -> bool:
    """Equal shapes and values, NaN equal to NaN (``psi_all`` pads missing orders with NaN)."""
    return a.shape == b.shape and a.dtype == b.dtype and bool(
        ((a == b) | (a.isnan() & b.isnan())).all())


def trace(fn: Callable[[Tensor, Tensor | None], tuple[Tensor, ...]], x: Tensor,
          pen: Tensor | None) -> Callable[..., tuple[Tensor, ...]] | None:
    """A traced ``fn`` for inputs shaped like ``(x, pen)``, or None where it is refused.

    Refused: a graph with a refused operation (see :data:`_REFUSED`), a tracing error, or
    results other than ``fn``'s own at ``(x, pen)``.
    """
    def pure(*inputs: Tensor) -> tuple[Tensor, ...]:
        return fn(inputs[0], inputs[1] if len(inputs) > 1 else None)

    return trace_args(pure, (x,) if pen is None else (x, pen))


def trace_args(fn: Callable[..., tuple[Tensor, ...]],
               args: tuple[Tensor, ...]) -> Callable[..., tuple[Tensor, ...]] | None:
    """``fn(*args)`` (tensors in, a tuple of tensors out) as a traced graph, or None.

    The graph is checked against ``fn(*args)`` bit for bit, and refused as :func:`trace` says.
    Tensors that ``fn`` reads from outside its arguments are folded in as constants.
    """
    global _ACTIVE
    from torch.fx.experimental.proxy_tensor import make_fx

    outer, _ACTIVE = _ACTIVE, True
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            graph = make_fx(fn)(*args)
            _drop_identities(graph.graph)
            graph.graph.eliminate_dead_code()
            graph.recompile()
            for node in graph.graph.nodes:
                name = str(node.target)
                if node.op == "call_function" and any(word in name for word in _REFUSED):
                    return None
            traced: Any = torch.jit.trace(graph, args, check_trace=False)
            traced = torch.jit.freeze(traced.eval())  # (state-independent parts folded)
            want, got = fn(*args), traced(*args)
    except Exception:  # noqa: BLE001 (any failure to trace means: run eagerly)
        return None
    finally:
        _ACTIVE = outer
    if len(want) != len(got) or not all(_same(a, b) for a, b in zip(want, got, strict=True)):
        return None
    return traced


def _drop_identities(graph: Any) -> None:
    """Bypass the graph's operations that return their input's values exactly.

    ``alias`` and ``detach`` (no gradient is taken of a traced graph), ``x ** 1``, ``x * 1``
    and ``x * ones`` (exact in IEEE arithmetic, NaN and -0 included) are replaced by their
    input where the shape and dtype agree. Known all-ones tensors: ``ones_like``, ``ones``,
    ``x ** 0`` (1 for every x, NaN included) and views of them (autodiff seeds its gradients
    with them).
    """
    aten = torch.ops.aten
    same = {aten.alias.default, aten.detach.default}
    one = {aten.pow.Tensor_Scalar, aten.mul.Scalar}
    views = {aten.expand.default, aten.squeeze.dim, aten.squeeze.default, aten.unsqueeze.default,
             aten.view.default, aten._unsafe_view.default, aten.select.int, aten.alias.default}
    ones: set[Any] = set()

    def like(node: Any, source: Any) -> bool:
        value, given = node.meta.get("val"), getattr(source, "meta", {}).get("val")
        return (isinstance(value, Tensor) and isinstance(given, Tensor)
                and value.shape == given.shape and value.dtype == given.dtype)

    for node in list(graph.nodes):
        if node.op != "call_function":
            continue
        target, args = node.target, node.args
        source = args[0] if args else None
        if target in (aten.ones_like.default, aten.ones.default) or (
                target is aten.pow.Tensor_Scalar and len(args) == 2 and args[1] == 0):
            ones.add(node)
        elif target in views and source in ones:
            ones.add(node)
        elif target in same or (target in one and len(args) == 2 and args[1] == 1):
            if like(node, source):
                node.replace_all_uses_with(source)
        elif target is aten.mul.Tensor and len(args) == 2 and not node.kwargs:
            for kept, seed in (args, args[::-1]):
                if seed in ones and like(node, kept):
                    node.replace_all_uses_with(kept)
                    break
