"""Batched differentiable QPs: exact active-set enumeration and a primal-dual interior point."""

from ._info import QPInfo as QPInfo
from ._solve import solve_qp as solve_qp

__all__ = ["QPInfo", "solve_qp"]
