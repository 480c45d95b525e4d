"""``TrainedPolicy.control``: the applied control of a trained robot-task policy.

The reference that :mod:`abnet.export` checks its exported files against.

One state of a BarrierNet model (``bnet``, ``abnet``, ``abnet-sc``) on the CPU, with an HOCBF
built with ``trace=True``, takes the batch-1 path (:func:`_batch1`): the observation, its
normalisation, the heads, the lower-order branch, the HOCBF rows and the fusion weights as one
traced graph (``abnet/cbf/_trace.py``; checked bit for bit against the same computation done
eagerly when it is traced), then the QP's small-problem path and the fusion. The graph takes
the policy's parameters and buffers, the normalisation statistics and the inputs as arguments,
so it reads their current values; it is traced again for another input layout, dtype, mode or
tensor (a parameter replaced by another tensor), and the policy's module tree is checked on
every call (a submodule, parameter or buffer added, removed or replaced: read again).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..cbf import _trace
from ..nn._abnet import _fuse
from ..qp import _fast, solve_qp

__all__ = ["ABNET_MODELS", "CONTROL_PLAN", "ControlInfo", "policy_control"]

ABNET_MODELS = ("bnet", "bnet-up", "abnet", "abnet-sc")
_BATCH1_MODELS = ("bnet", "abnet", "abnet-sc")  # (bnet-up fuses by the KDE mode instead)
CONTROL_PLAN = "_control_plan"  # the batch-1 path's record in a TrainedPolicy's __dict__
_MAX_GRAPHS = 8  # graphs kept per policy (the oldest goes first)


@dataclass(frozen=True)
class ControlInfo:
    """What :func:`policy_control` computed besides the control.

    Attributes:
        feasible: ``(B,)`` bool, True iff every QP the policy solved for the sample was
            feasible (always True for models without a QP).
    """

    feasible: Tensor


def _env(trained: Any) -> Any:
    """The task's simulator for the observation, made once per policy and task."""
    cached = trained.__dict__.get("_control_env")
    if cached is None or cached[0] is not trained.task:
        cached = trained.__dict__["_control_env"] = (trained.task, trained.task.make_env())
    return cached[1]


def _observation(trained: Any, state: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
    """True state and normalised observation in the policy's dtype, ``(B, n)`` and ``(B, d)``."""
    env = _env(trained)
    n, g = env.state_dim, env.goal_dim
    for name, t, dim in (("state", state, n), ("goal", goal, g)):
        if not isinstance(t, Tensor) or not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor of shape (B, {dim}), got "
                            f"{t.dtype if isinstance(t, Tensor) else type(t).__name__}")
        if t.dim() != 2 or t.shape[-1] != dim:
            raise ValueError(f"{name} must have shape (B, {dim}) for {trained.task.name}, got "
                             f"{tuple(t.shape)}")
    if state.shape[0] != goal.shape[0]:
        raise ValueError(f"state and goal must have the same batch size, got {tuple(state.shape)}"
                         f" and {tuple(goal.shape)}")
    for name, t in (("state", state), ("goal", goal)):
        bad = ~torch.isfinite(t).all(-1)
        if bool(bad.any()):
            row = int(torch.nonzero(bad)[0, 0])
            raise ValueError(f"{name} must be finite: sample {row} is {t[row].tolist()} "
                             f"({int(bad.sum())} of {t.shape[0]} samples hold NaN or inf)")
    param = next(trained.policy.parameters())
    # the inputs go to the policy's device
    return _inputs(env, trained.stats, state, goal, param.dtype, param.device)


def _inputs(env: Any, stats: Any, state: Tensor, goal: Tensor, dtype: torch.dtype,
            device: torch.device) -> tuple[Tensor, Tensor]:
    """:func:`_observation` after its checks: ``x (B, n)`` and ``z (B, d)`` in ``dtype``."""
    obs = env.observation(state.to(device, torch.float64), goal.to(device, torch.float64))
    return state.to(device, dtype), stats.normalize(obs).to(dtype)


def policy_control(
    trained: Any, state: Tensor, goal: Tensor, *, return_info: bool = False
) -> Tensor | tuple[Tensor, ControlInfo]:
    """Applied control of a trained robot-task policy, in raw units (no input noise).

    Args:
        trained: a :class:`abnet.train.TrainedPolicy`.
        state: ``(B, n)`` true states.
        goal: ``(B, g)`` goals (robot2d: the destination offset; manipulator: the target).
        return_info: also return a :class:`ControlInfo`.

    Returns:
        ``u (B, q)`` in the policy's dtype, on its device (the inputs move there), or
        ``(u, info)``.

    Raises:
        TypeError: non-tensor or non-floating inputs.
        ValueError: shapes other than ``(B, n)`` and ``(B, g)`` with one ``B``, or a state
            or goal holding NaN or inf (``info.feasible`` is False where ``u`` itself comes
            out non-finite from finite inputs).
    """
    if not return_info and trained.policy.name in _BATCH1_MODELS:
        grad = torch.is_grad_enabled()
        torch._C._set_grad_enabled(False)  # (what torch.no_grad sets, without its context)
        try:
            u = _batch1(trained, state, goal)
        finally:
            torch._C._set_grad_enabled(grad)
        if u is not None:
            return u
    x, z = _observation(trained, state, goal)
    policy = trained.policy
    with torch.no_grad():
        if policy.name in ABNET_MODELS:
            z_heads, z_lower = policy.head_inputs(z)  # (z, None) unless input_subsets
            if not return_info and policy.name != "bnet-up":
                # the same u (up to the rounding of the heads' products: the net sees one
                # shared input, not per-head copies); without return_info the net skips its
                # safety certificate and info record (~10% of a batch-1 call)
                return policy.net(x, z_heads, z_lower=z_lower)
            u, info = policy.net(x, z_heads, z_lower=z_lower, return_info=True)
            feasible = info.qp.feasible.all(0)
            if policy.name == "bnet-up":  # KDE-mode fusion of the heads' controls
                u = policy.act(x, z).u
        elif policy.name == "dfb":
            u_net = policy.net(z)[0]
            lower, top = policy._penalties(x)
            A, b = policy.hocbf.rows(policy.hocbf.terms(x, lower), top)
            u, qp = solve_qp(None, -u_net, A, b, return_info=True)
            feasible = qp.feasible
        else:
            u = policy.act(x, z).u
            feasible = torch.ones(u.shape[0], dtype=torch.bool, device=u.device)
    feasible = feasible & torch.isfinite(u).all(-1)  # an overflow inside is not a control
    return (u, ControlInfo(feasible)) if return_info else u


@dataclass(eq=False)
class _Plan:
    """What :func:`_batch1` reads of one policy: made once, again where the tree changes.

    Attributes:
        policy, task, env: the policy and task it was made for, the task's simulator.
        tree: the policy's module tree (``abnet.cbf._trace.module_tree``).
        modules: the policy's modules (their training flags are part of a graph's key).
        slots: ``(dict, name)`` of every parameter, then every buffer, where it lives (its
            module's ``_parameters`` or ``_buffers``); ``names`` their names in the policy.
        unset: the slots of parameters and buffers that were None (a tensor there: a new
            plan).
        shapes: the input shapes ``(1, n)``, ``(1, g)``.
        graphs: ``{key: _Graph}`` (see :func:`_batch1`).
    """

    policy: Any
    task: Any
    env: Any
    tree: list[tuple[Any, ...]]
    modules: list[torch.nn.Module]
    slots: list[tuple[dict[str, Any], str]]
    names: list[str]
    unset: list[tuple[dict[str, Any], str]]
    shapes: tuple[tuple[int, int], tuple[int, int]]
    graphs: dict[Any, Any]


def _new_plan(trained: Any) -> _Plan:
    policy = trained.policy
    env = _env(trained)
    modules = dict(policy.named_modules())
    slots, names, unset = [], [], []
    for kind in ("_parameters", "_buffers"):
        for prefix, m in modules.items():
            for name, value in getattr(m, kind).items():
                if value is None:
                    unset.append((getattr(m, kind), name))
                else:
                    slots.append((getattr(m, kind), name))
                    names.append(f"{prefix}.{name}" if prefix else name)
    return _Plan(policy, trained.task, env, _trace.module_tree(policy), list(modules.values()),
                 slots, names, unset, ((1, env.state_dim), (1, env.goal_dim)), {})


def _batch1(trained: Any, state: Any, goal: Any) -> Tensor | None:
    """:func:`policy_control`'s ``u`` of one state by the traced graph, or None (not here).

    None where the inputs are not one finite CPU state and goal of the right shapes (the
    general path then checks them and raises its errors), for a policy not on the CPU, an
    HOCBF without ``trace=True``, and where the graph is refused (it is not traced again
    for that key). Gradients are off (the caller's business).
    """
    if type(state) is not Tensor or type(goal) is not Tensor:
        return None
    plan = trained.__dict__.get(CONTROL_PLAN)
    if plan is None or plan.policy is not trained.policy or plan.task is not trained.task \
            or not _trace.same_tree(plan.tree) or any(d[k] is not None for d, k in plan.unset):
        plan = trained.__dict__[CONTROL_PLAN] = _new_plan(trained)
    net = plan.policy.net
    hocbf = net.hocbf
    if not getattr(hocbf, "trace", False) or (state.shape, goal.shape) != plan.shapes \
            or not (state.is_floating_point() and goal.is_floating_point()) \
            or not _trace.usable(state, goal):
        return None
    if not (all(map(math.isfinite, state.tolist()[0]))
            and all(map(math.isfinite, goal.tolist()[0]))):
        return None
    tensors = [d[k] for d, k in plan.slots]
    stats = trained.stats
    first = tensors[0]  # (the policy's dtype and device, as _observation reads them)
    if first.device.type != "cpu":
        return None
    options = (net.qp_method, net.on_infeasible)
    key = (state.dtype, goal.dtype, state.stride(), goal.stride(), first.dtype, type(stats),
           tuple(m.training for m in plan.modules), options, id(stats.mean), id(stats.std),
           tuple(map(id, tensors)))
    entry = plan.graphs.get(key)
    if entry is None or entry.hocbf is not hocbf:
        if len(plan.graphs) >= _MAX_GRAPHS:
            del plan.graphs[next(iter(plan.graphs))]
        entry = plan.graphs[key] = _Graph(hocbf, _trace_step(trained, plan, state, goal, tensors),
                                          (stats.mean, stats.std, tensors))
    if entry.graph is None:
        return None
    try:
        *data, w = entry.graph(state, goal, stats.mean, stats.std, *tensors)
    except RuntimeError:  # (e.g. a tensor moved to another device: the general path says)
        return None
    if not net.learn_H:
        data.insert(0, None)
    if entry.solve is None:  # (the QP's checks once, on the graph's first outputs)
        entry.solve = _fast.solver_for(*data, *options) or _solve_qp(options)
    u_heads = entry.solve(*data)
    if u_heads is None:
        u_heads = _solve_qp(options)(*data)
    return _fuse(w, u_heads)


def _solve_qp(options: tuple[str, str]) -> Any:
    """``solve_qp`` with the net's ``method`` and ``on_infeasible``."""
    def solve(H: Tensor | None, F: Tensor, A: Tensor, b: Tensor) -> Tensor:
        return solve_qp(H, F, A, b, method=options[0], on_infeasible=options[1])

    return solve


@dataclass(eq=False)
class _Graph:
    """One graph of a :class:`_Plan`.

    Attributes:
        hocbf: the HOCBF it was traced with.
        graph: the traced graph, or None (refused: the general path runs).
        keep: the tensors of its key (their ids stay theirs while it lives).
        solve: the QP's solver for the graph's outputs (``abnet.qp._fast.solver_for``, or
            ``solve_qp`` where that declines), made on first use.
    """

    hocbf: Any
    graph: Any
    keep: tuple[Any, ...]
    solve: Any = None


class _Step(torch.nn.Module):
    """What the batch-1 graph computes, as a module around the policy (for tracing)."""

    def __init__(self, policy: Any, env: Any, stats: Any) -> None:
        super().__init__()
        self.policy = policy
        self.env = env
        self.stats = stats

    def forward(self, state: Tensor, goal: Tensor, mean: Tensor, std: Tensor
                ) -> tuple[Tensor, ...]:
        param = next(self.policy.parameters())
        stats = dataclasses.replace(self.stats, mean=mean, std=std)
        x, z = _inputs(self.env, stats, state, goal, param.dtype, param.device)
        z, z_lower = self.policy.head_inputs(z)
        net = self.policy.net
        return (*net._qp_data(x, z, z_lower), net.weights)


def _trace_step(trained: Any, plan: _Plan, state: Tensor, goal: Tensor,
                tensors: list[Tensor]) -> Any:
    """:class:`_Step` as a traced graph of ``(state, goal, mean, std, *tensors)``, or None."""
    stats = trained.stats
    if not (isinstance(stats.mean, Tensor) and isinstance(stats.std, Tensor)):
        return None
    step = _Step(plan.policy, plan.env, stats)
    names = [f"policy.{name}" for name in plan.names]

    def pure(state: Tensor, goal: Tensor, mean: Tensor, std: Tensor, *values: Tensor
             ) -> tuple[Tensor, ...]:
        return torch.func.functional_call(step, dict(zip(names, values, strict=True)),
                                          (state, goal, mean, std))

    return _trace.trace_args(pure, (state, goal, stats.mean, stats.std, *tensors))
