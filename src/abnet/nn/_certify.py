"""The HOCBF margin of a control: the quantity Theorems 3.1 and 3.2 keep nonnegative."""

from __future__ import annotations

from typing import Any

from torch import Tensor

__all__ = ["certify"]


def certify(hocbf: Any, x: Tensor, u: Tensor, lower: Tensor | None, top: Tensor) -> Tensor:
    """HOCBF margin ``L_f psi_{m-1} + L_g psi_{m-1} u + p_m alpha_m(psi_{m-1})`` (eq. 8).

    A margin ``>= 0`` for constraint ``j`` means ``u`` satisfies that constraint's HOCBF
    condition at ``x``, which (Theorem 3.1, from ``b_j(x(t_0)) >= 0``) keeps ``b_j >= 0``.

    For one head pass that head's ``u_k`` and ``p_{m,k}``. For the fused control of an ABNet
    pass ``top = info.fused_top`` (``sum_k w_k p_{m,k}``): the proof of Theorem 3.1 shows the
    fused control satisfies the HOCBF constraint with that class-K coefficient, so its margin
    is ``sum_k w_k margin_k >= 0`` whenever every head's QP was feasible.

    Args:
        hocbf: the ``abnet.cbf.HOCBF`` the model was built on.
        x: ``(B, n)`` states.
        u: ``(B, q)`` controls (or ``(h, B, q)``, one per head).
        lower: ``(B, J, M_low)`` lower-order penalties (``info.lower``), or ``None`` when all
            relative degrees are 1.
        top: ``(B, J)`` top-order penalties (or ``(h, B, J)`` per head).

    Returns:
        ``(B, J)`` margins (``(h, B, J)`` for per-head inputs).

    Example:
        >>> u, info = model(x, z, return_info=True)  # doctest: +SKIP
        >>> certify(model.hocbf, x, u, info.lower, info.fused_top).min() >= -1e-9  # doctest: +SKIP
    """
    terms = hocbf.terms(x, lower)
    return terms.margin(u, top)
