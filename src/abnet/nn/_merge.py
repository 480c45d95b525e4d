"""Merging ABNets (Theorem 3.2) and tying per-head cross connections (eq. 8, Algorithm 1)."""

from __future__ import annotations

import torch

from ._abnet import ABNet
from ._stacked import StackedMLP

__all__ = ["merge", "tie_lower"]

_TIE_CHOICES = ("first", "mean")
# ABNet options besides the sizes that merge compares (the result is rebuilt with a's).
_REBUILT_OPTIONS = ("activation", "dropout", "h_eps", "qp_method", "on_infeasible",
                    "constant_lower", "lower_floor")


def _show(value: object) -> str:
    """A readable form of an option: a class by its name, anything else by its repr."""
    return value.__name__ if isinstance(value, type) else repr(value)


def _check_tie(tie: object, *, allow_none: bool) -> None:
    if tie is None and allow_none:
        return
    if isinstance(tie, str) and tie in _TIE_CHOICES:
        return
    choices = ("None", *map(repr, _TIE_CHOICES)) if allow_none else tuple(map(repr, _TIE_CHOICES))
    raise ValueError(f"tie must be one of {', '.join(choices)}, got {tie!r}")


def _same_values(a: StackedMLP, b: StackedMLP) -> bool:
    return a.heads == b.heads and a.same_shape(b) and all(
        torch.equal(pa, pb) for pa, pb in zip(a.parameters(), b.parameters(), strict=True)
    )


def tie_lower(model: ABNet, tie: str | int = "first") -> ABNet:
    """Give all heads one lower-order branch, so Theorem 3.1 applies (Algorithm 1).

    After head-by-head training with ``lower="per_head"``, "choose a p_i from one of the
    BarrierNets (or take an average)": ``tie="first"`` keeps head 0's branch, an ``int`` k keeps
    head k's, ``tie="mean"`` keeps all branches and averages their penalties (after the
    nonnegativity map) at forward time. A shared model is returned as a copy for ``"mean"``;
    ``"first"``/``k`` then select among its stored branches (only a ``tie="mean"`` result has
    more than one).

    Args:
        model: the ABNet to tie.
        tie: ``"first"``, ``"mean"`` or a branch index.

    Returns:
        A new ABNet (parameters copied) with ``lower="shared"`` and the same heads and fusion
        weights; ``model`` is unchanged.
    """
    if not isinstance(model, ABNet):
        raise TypeError(f"model must be an ABNet, got {type(model).__name__}")
    branch = model.lower_branch
    if isinstance(tie, int) and not isinstance(tie, bool):
        n_branches = 0 if branch is None else branch.heads
        if not 0 <= tie < max(n_branches, 1):
            raise ValueError(
                f"tie index must be in [0, {n_branches}) (the model's lower branches), got {tie}"
            )
        index: list[int] | None = [tie]
    else:
        _check_tie(tie, allow_none=False)
        index = [0] if tie == "first" else None
    new_branch = None if branch is None else StackedMLP.stack([branch], index=index)
    return model._rebuild(
        model.heads, StackedMLP.stack([model.trunk]), new_branch, "shared", model.theta
    )


def merge(a: ABNet, b: ABNet, *, tie: str | None = None) -> ABNet:
    """Merge two ABNets (or BarrierNets) into one with ``h_a + h_b`` heads (Theorem 3.2).

    The heads of ``a`` come first, then those of ``b``; each keeps its parameters, so head
    ``k`` of the result returns exactly what it returned in its model (given the same
    lower-order penalties). The fusion weights are ``w = [h_a w_a, h_b w_b] / (h_a + h_b)``:
    each model contributes in proportion to its head count and, inside it, by its own
    weights (two BarrierNets: 1/2 each). They are convex, so by the proof of Theorem 3.1 the
    merged control satisfies the HOCBF constraint with top penalty ``sum_k w_k p_{m,k}``.

    The proof needs one lower-order branch (cross connection, eq. 8) for all heads. If both
    models share one whose parameters are equal, it is kept. Otherwise (different parameters,
    e.g. two separately trained BarrierNets, or a ``lower="per_head"`` model) ``tie`` must say
    what to do: ``"first"`` uses ``a``'s branch (head 0's for a per-head ``a``), ``"mean"``
    stores every branch of both models and averages their penalties at forward time (uniform
    over the stored branches).

    Args:
        a: first model.
        b: second model, on the same HOCBF object, with the same observation size, layer
            sizes, penalty map, ``learn_H``, activation, dropout, ``h_eps``, ``qp_method``,
            ``on_infeasible``, dtype and device (a ValueError names the first that differs).
        tie: ``None``, ``"first"`` or ``"mean"``.

    Returns:
        A new :class:`ABNet` (parameters copied) with ``lower="shared"``.
    """
    for name, model in (("a", a), ("b", b)):
        if not isinstance(model, ABNet):
            raise TypeError(f"{name} must be an ABNet, got {type(model).__name__}")
    _check_tie(tie, allow_none=True)
    if a.hocbf is not b.hocbf:
        raise ValueError("merge needs two models built on the same HOCBF object (a.hocbf is "
                         "b.hocbf); got different HOCBF objects")
    checks = {
        "in_features": (a.in_features, b.in_features),
        "trunk layer sizes": (a.trunk.hidden, b.trunk.hidden),
        "learn_H": (a.learn_H, b.learn_H),
        "penalty": ((a.penalty, a.penalty_scale), (b.penalty, b.penalty_scale)),
        "dtype": (a.theta.dtype, b.theta.dtype),
        "device": (a.theta.device, b.theta.device),
    }
    # The merged model is rebuilt with a's options: any option that changes what a head
    # computes (or how its QP is solved) must agree, else b's heads would change output.
    for option in _REBUILT_OPTIONS:
        checks[option] = (a._config[option], b._config[option])
    for what, (va, vb) in checks.items():
        if va != vb:
            raise ValueError(
                f"merge needs the same {what}, got {_show(va)} (a) and {_show(vb)} (b)"
            )
    branch = _merged_lower(a, b, tie)
    h_a, h_b = a.heads, b.heads
    w = torch.cat([h_a * a.weights.detach(), h_b * b.weights.detach()]) / (h_a + h_b)
    return a._rebuild(
        h_a + h_b, StackedMLP.stack([a.trunk, b.trunk]), branch, "shared", torch.log(w)
    )


def _merged_lower(a: ABNet, b: ABNet, tie: str | None) -> StackedMLP | None:
    ba, bb = a.lower_branch, b.lower_branch
    if ba is None and bb is None:
        return None
    if ba is None or bb is None:  # pragma: no cover - same HOCBF means same num_lower
        raise ValueError("merge: one model has lower-order penalties and the other has none")
    if not ba.same_shape(bb):
        raise ValueError(
            f"merge needs the same lower-branch layer sizes, got {ba.hidden} (a) and "
            f"{bb.hidden} (b)"
        )
    if a.lower == "shared" and b.lower == "shared" and _same_values(ba, bb):
        return StackedMLP.stack([ba])
    if tie is None:
        reason = (
            "a is lower='per_head'" if a.lower == "per_head" else
            "b is lower='per_head'" if b.lower == "per_head" else
            "their shared branches have different parameters"
        )
        raise ValueError(
            f"merge: the lower-order penalty branches (the eq. 8 cross connection) differ "
            f"({reason}), so the merged heads would not share psi_1..psi_(m-1) and Theorem "
            "3.1 would not apply; pass tie='first' to use a's branch or tie='mean' to "
            "average all branches"
        )
    if tie == "first":
        return StackedMLP.stack([ba], index=[0] if a.lower == "per_head" else None)
    return StackedMLP.stack([ba, bb])  # tie == "mean"
