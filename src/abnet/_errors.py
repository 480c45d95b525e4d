"""Exceptions shared across the package."""

from __future__ import annotations

__all__ = ["InfeasibleQPError"]


class InfeasibleQPError(RuntimeError):
    """Raised by ``solve_qp(..., on_infeasible="raise")`` when some QPs have no feasible point.

    Attributes:
        indices: tuple of batch-index tuples (one per infeasible QP) into the broadcast
            leading shape of the problem.
        max_violation: the least achievable constraint violation of each listed QP.
    """

    def __init__(self, indices: tuple[tuple[int, ...], ...], max_violation: tuple[float, ...]):
        self.indices = indices
        self.max_violation = max_violation
        pairs = zip(indices[:10], max_violation[:10], strict=False)
        shown = ", ".join(f"{i} (violation {v:.3g})" for i, v in pairs)
        more = f" and {len(indices) - 10} more" if len(indices) > 10 else ""
        super().__init__(f"{len(indices)} infeasible QP(s) at batch indices {shown}{more}")
