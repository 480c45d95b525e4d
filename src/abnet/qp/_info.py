"""The batched diagnostics record returned by ``solve_qp(..., return_info=True)``."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class QPInfo:
    """Per-sample diagnostics of a batched QP solve (all tensors detached).

    Attributes:
        feasible: ``(...)`` bool; True where ``u`` is a verified solution that satisfies every
            row to ``1e-7 (|b_j| + |a_j| (|u| + |u_0|))`` (``u_0 = -H⁻¹F``). False where
            ``A u <= b`` has no solution, or where no method could verify one; ``u`` is then
            the least-violation control.
        max_violation: ``(...)`` ``max(0, max_j (A u - b)_j)`` at the returned ``u`` (after
            rounding to the output dtype).
        active: ``(..., m)`` bool; constraints binding at ``u``: ``(A u - b)_j`` above
            ``-tol (|b_j| + |a_j| (|u| + |u_0|))``, ``tol`` = 1e-7 in float64, 1e-4 in float32.
        iterations: ``(...)`` long, interior-point iterations, or ``None`` for the explicit
            method.
        method: ``"explicit"`` or ``"general"``, the method that was used.
    """

    feasible: torch.Tensor
    max_violation: torch.Tensor
    active: torch.Tensor
    iterations: torch.Tensor | None
    method: str
