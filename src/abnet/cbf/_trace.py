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


def usable(x: Tensor, pen: Tensor | None) -> bool:
    """Whether ``(x, pen)`` may run a traced graph: one CPU state, no gradient wanted."""
    if x.shape[:-1].numel() != 1 or torch.is_inference_mode_enabled():
        return False
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return False
    for t in (x, pen):
        if t is None:
            continue
        if type(t) is not torch.Tensor or not t.is_cpu or (
                torch.is_grad_enabled() and t.requires_grad) or \
                torch._C._functorch.is_functorch_wrapped_tensor(t):
            return False
    return True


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
    from torch.fx.experimental.proxy_tensor import make_fx

    args = (x,) if pen is None else (x, pen)

    def pure(*inputs: Tensor) -> tuple[Tensor, ...]:
        return fn(inputs[0], inputs[1] if len(inputs) > 1 else None)

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            graph = make_fx(pure)(*args)
            _drop_identities(graph.graph)
            graph.graph.eliminate_dead_code()
            graph.recompile()
            for node in graph.graph.nodes:
                name = str(node.target)
                if node.op == "call_function" and any(word in name for word in _REFUSED):
                    return None
            traced: Any = torch.jit.trace(graph, args, check_trace=False)
            traced = torch.jit.freeze(traced.eval())  # (state-independent parts folded)
            want, got = fn(x, pen), traced(*args)
    except Exception:  # noqa: BLE001 (any failure to trace means: run eagerly)
        return None
    if len(want) != len(got) or not all(_same(a, b) for a, b in zip(want, got, strict=True)):
        return None
    return traced


def _drop_identities(graph: Any) -> None:
    """Bypass the graph's operations that return their input's values exactly.

    ``alias`` and ``detach`` (no gradient is taken of a traced graph), ``x ** 1`` and ``x * 1``
    (exact in IEEE arithmetic) are replaced by their input where the shape and dtype agree.
    """
    aten = torch.ops.aten
    same = {aten.alias.default, aten.detach.default}
    one = {aten.pow.Tensor_Scalar, aten.mul.Scalar}
    for node in list(graph.nodes):
        if node.op != "call_function":
            continue
        source = node.args[0] if node.args else None
        if node.target in same or (node.target in one and len(node.args) == 2
                                   and node.args[1] == 1):
            value, given = node.meta.get("val"), getattr(source, "meta", {}).get("val")
            if (isinstance(value, Tensor) and isinstance(given, Tensor)
                    and value.shape == given.shape and value.dtype == given.dtype):
                node.replace_all_uses_with(source)
