"""``TrainedPolicy.control``: the applied control of a trained robot-task policy.

The reference that :mod:`abnet.export` checks its exported files against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

__all__ = ["ABNET_MODELS", "ControlInfo", "policy_control"]

ABNET_MODELS = ("bnet", "bnet-up", "abnet", "abnet-sc")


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
    dtype, device = param.dtype, param.device  # the inputs go to the policy's device
    obs = env.observation(state.to(device, torch.float64), goal.to(device, torch.float64))
    z = trained.stats.normalize(obs)
    return state.to(device, dtype), z.to(dtype)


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
            from ..qp import solve_qp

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
