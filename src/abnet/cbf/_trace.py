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


def module_tree(module: torch.nn.Module) -> list[tuple[Any, ...]]:
    """``module``'s tree as :func:`same_tree` checks it.

    Each module with its parent, its name there and its numbers of children, parameters and
    buffers: a module, parameter or buffer added, removed or replaced (as an attribute of its
    parent) changes it.
    """
    return [(m, module.get_submodule(full.rpartition(".")[0]) if full else None,
             full.rpartition(".")[2], len(m._modules), len(m._parameters), len(m._buffers))
            for full, m in module.named_modules(remove_duplicate=False)]


def same_tree(tree: list[tuple[Any, ...]]) -> bool:
    """Whether the modules of ``tree`` (see :func:`module_tree`) are still as recorded."""
    return all((parent is None or parent._modules.get(name) is m) and len(m._modules) == n_mod
               and len(m._parameters) == n_par and len(m._buffers) == n_buf
               for m, parent, name, n_mod, n_par, n_buf in tree)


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
    Tensors that ``fn`` reads from outside its arguments are folded in as constants, and so
    are the operations that read no argument (:func:`_fold_constants`; where the folded graph
    fails the check, the graph as recorded is tried instead).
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
            want = fn(*args)
            for candidate in (_folded(graph), graph):
                traced = _checked(candidate, args, want)
                if traced is not None:
                    return traced
    except Exception:  # noqa: BLE001 (any failure to trace means: run eagerly)
        return None
    finally:
        _ACTIVE = outer
    return None


def _checked(graph: Any, args: tuple[Tensor, ...], want: tuple[Tensor, ...]) -> Any:
    """``graph`` handed to TorchScript, or None where that fails or its results differ."""
    if graph is None:
        return None
    try:
        traced: Any = torch.jit.trace(graph, args, check_trace=False)
        traced = torch.jit.freeze(traced.eval())  # (state-independent parts folded)
        got = traced(*args)
    except Exception:  # noqa: BLE001
        return None
    if len(want) != len(got) or not all(_same(a, b) for a, b in zip(want, got, strict=True)):
        return None
    return traced


def _folded(module: Any) -> Any:
    """:func:`_fold_constants` of ``module``, or None where it declines or fails."""
    try:
        return _fold_constants(module)
    except Exception:  # noqa: BLE001 (the graph as recorded is used then)
        return None


def _fold_constants(module: Any) -> Any:
    """A copy of the graph module ``module`` with the operations that read no input folded.

    Such operations (autodiff's seeds, a constant ``g(x)`` built in place by ``zeros`` and
    ``copy_``) are run once here, and their values, where inputs meet them, become constants
    of the graph. ``torch.jit.freeze`` folds pure operations of constants as well, but not
    those that write into a tensor. None where there is nothing to fold or folding is not
    known to be safe: a graph output that reads no input (it would return the same tensor on
    every call), an operation of unknown effects, an input-dependent operation writing into a
    constant, or a constant written after an input-dependent operation first reads one.
    """
    import copy

    import torch.fx as fx

    nodes = list(module.graph.nodes)
    dependent: set[Any] = set()
    for node in nodes:
        if node.op not in ("placeholder", "get_attr", "call_function", "output") or (
                node.op == "output" and node is not nodes[-1]):
            return None
        if node.op == "placeholder" or any(a in dependent for a in node.all_input_nodes):
            dependent.add(node)
    const = [n for n in nodes if n.op != "output" and n not in dependent]
    if not any(n.op == "call_function" for n in const):
        return None

    def writes(node: Any) -> bool | None:  # None: unknown
        schema = getattr(node.target, "_schema", None)
        return None if schema is None else schema.is_mutable

    order = {n: i for i, n in enumerate(nodes)}
    meets = [n for n in nodes if n in dependent and n.op == "call_function"
             and any(a not in dependent for a in n.all_input_nodes)]
    if not meets or any(a not in dependent for a in nodes[-1].all_input_nodes) or any(
            writes(n) is not False for n in meets) or any(
            order[n] > order[meets[0]] and writes(n) is not False
            for n in const if n.op == "call_function"):
        return None
    values: dict[Any, Any] = {}
    for n in const:
        if n.op == "get_attr":
            value = getattr(module, n.target)
            values[n] = value.clone() if isinstance(value, Tensor) else value
        else:
            values[n] = n.target(*fx.node.map_arg(n.args, values.__getitem__),
                                 **fx.node.map_arg(n.kwargs, values.__getitem__))
    read = [n for n in const if any(u in dependent for u in n.users)]
    if not all(isinstance(values[n], Tensor) for n in read):
        return None
    folded = fx.GraphModule(module, copy.deepcopy(module.graph))
    graph = folded.graph
    twin = dict(zip(nodes, graph.nodes, strict=True))  # (the copy's nodes, in the same order)
    kept = {twin[n] for n in const}
    for k, n in enumerate(read):
        folded.register_buffer(f"_folded_{k}", values[n])
        with graph.inserting_before(twin[meets[0]]):
            attr = graph.get_attr(f"_folded_{k}")
        twin[n].replace_all_uses_with(attr, delete_user_cb=lambda user: user not in kept)
    for n in reversed(const):  # (each is read by later constants only, or by none now)
        graph.erase_node(twin[n])
    folded.recompile()
    return folded


def _drop_identities(graph: Any) -> None:
    """Bypass the graph's operations that return their input's values exactly.

    ``alias`` and ``detach`` (no gradient is taken of a traced graph), ``x ** 1``, ``x * 1``
    and ``x * ones`` (exact in IEEE arithmetic, NaN and -0 included) are replaced by their
    input where the shape and dtype agree, and views (``expand``, ``view``, ...) that keep
    their input's shape and strides. Known all-ones tensors: ``ones_like``, ``ones``,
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
        elif target in views and like(node, source) and \
                node.meta["val"].stride() == source.meta["val"].stride():
            node.replace_all_uses_with(source)  # (the same shape and strides: no change)
        elif target is aten.mul.Tensor and len(args) == 2 and not node.kwargs:
            for kept, seed in (args, args[::-1]):
                if seed in ones and like(node, kept):
                    node.replace_all_uses_with(kept)
                    break
