"""2D robot obstacle avoidance (paper Sec. 4.1 and Appendix B.1).

Unicycle state ``x = (px, py, θ, v)`` and controls ``u = (u1, u2)`` (angular speed,
acceleration), eq. (robot_nom): ṗx = v cos θ, ṗy = v sin θ, θ̇ = u1, v̇ = u2. Each circular
obstacle j gives b_j(x) = (px - x_j)² + (py - y_j)² - R_j² >= 0, of relative degree 2. The
goal is the destination offset ``dst``: the robot heads for (goal_x, y_ref + dst), and the
model input is (px, py, θ, v, dst) as in the authors' data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..cbf import SafetyConstraint
from ._base import ObstacleGoalEnv

__all__ = ["Robot2D"]


def _obstacle_table(obstacles: object) -> tuple[tuple[float, float, float], ...]:
    try:
        rows = tuple(tuple(float(v) for v in row) for row in obstacles)  # type: ignore[union-attr]
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"obstacles must be a sequence of (x, y, R) triples, received {obstacles!r}"
        ) from err
    if not rows or any(len(r) != 3 for r in rows):
        raise ValueError(
            f"obstacles must be a non-empty sequence of (x, y, R) triples, received {rows!r}"
        )
    if any(not r[2] > 0 for r in rows):
        raise ValueError(f"obstacle radii must be positive, received {[r[2] for r in rows]}")
    return rows


@dataclass(frozen=True)
class _CircleBarrier:
    """b(x) = (px - cx)² + (py - cy)² - r² of one obstacle.

    An object rather than a closure, so that the env pickles (vector envs, RL libraries).
    """

    cx: float
    cy: float
    r: float

    def __call__(self, x: Tensor) -> Tensor:
        return (x[..., 0] - self.cx) ** 2 + (x[..., 1] - self.cy) ** 2 - self.r * self.r


class Robot2D(ObstacleGoalEnv):
    """Batched unicycle robot with circular obstacles (Appendix B.1).

    State (px, py, θ, v), controls (angular speed, acceleration); the model input is
    (px, py, θ, v, dst), dst the destination offset.

    Args:
        obstacles: (x, y, R) of each circular obstacle; default the paper's (40, 15, 6).
        start: initial state (px, py, θ, v); default (5, 15, 0, 2).
        goal_x: x of every destination; default 64 (where the authors' trajectories end).
        y_ref: destination y is ``y_ref + dst``; default 15.
        dst_range: (low, high) of the destination offsets drawn by :meth:`sample_goals`.
        u_max: symmetric bounds (|u1|, |u2|) of the Gymnasium action box.
        dt: sampling time [s].
        dtype: dtype of created tensors (float64 by default).
        device: device of created tensors.

    Example:
        >>> env = Robot2D()
        >>> x = env.initial_state(3)
        >>> x_next, info = env.step(x, torch.zeros(3, 2, dtype=torch.float64))
        >>> x_next[0].tolist()
        [5.2, 15.0, 0.0, 2.0]
        >>> info.barrier.shape
        torch.Size([3, 1])
    """

    name = "robot2d"
    state_dim = 4
    control_dim = 2
    goal_dim = 1
    obs_dim = 5

    def __init__(
        self,
        *,
        obstacles: Sequence[Sequence[float]] = ((40.0, 15.0, 6.0),),
        start: Sequence[float] = (5.0, 15.0, 0.0, 2.0),
        goal_x: float = 64.0,
        y_ref: float = 15.0,
        dst_range: tuple[float, float] = (-10.0, 10.0),
        u_max: tuple[float, float] = (2.0, 5.0),
        dt: float = 0.1,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        self.obstacles = _obstacle_table(obstacles)
        start = tuple(float(s) for s in start)
        if len(start) != 4:
            raise ValueError(f"start must be (px, py, theta, v), received {start!r}")
        lo, hi = (float(d) for d in dst_range)
        if not lo <= hi:
            raise ValueError(
                f"dst_range must be (low, high) with low <= high, received {dst_range}"
            )
        if len(u_max) != 2 or any(not float(b) > 0 for b in u_max):
            raise ValueError(f"u_max must be two positive floats, received {u_max!r}")
        self.start = start
        self.goal_x = float(goal_x)
        self.y_ref = float(y_ref)
        self.dst_range = (lo, hi)
        self.u_max = (float(u_max[0]), float(u_max[1]))
        super().__init__(dt=dt, dtype=dtype, device=device)
        self._centres = self._tensor([o[:2] for o in self.obstacles])  # (J, 2)
        self._radii = self._tensor([o[2] for o in self.obstacles])  # (J,)
        self._constraints = [
            SafetyConstraint(self._single(j), relative_degree=2, name=f"obstacle{j}")
            for j in range(len(self.obstacles))
        ]

    def __repr__(self) -> str:
        return (
            f"Robot2D(obstacles={self.obstacles}, start={self.start}, goal_x={self.goal_x}, "
            f"y_ref={self.y_ref}, dst_range={self.dst_range}, dt={self.dt})"
        )

    def settings(self) -> dict[str, object]:
        """The constructor arguments as plain Python values (for dataset metadata)."""
        return {
            "obstacles": [list(o) for o in self.obstacles],
            "start": list(self.start),
            "goal_x": self.goal_x,
            "y_ref": self.y_ref,
            "dst_range": list(self.dst_range),
            "u_max": list(self.u_max),
            "dt": self.dt,
        }

    # --------------------------------------------------------------------- model
    def drift(self, x: Tensor) -> Tensor:
        """f(x) = (v cos θ, v sin θ, 0, 0); x (..., 4) -> (..., 4)."""
        theta, v = x[..., 2], x[..., 3]
        zero = torch.zeros_like(v)
        return torch.stack([v * torch.cos(theta), v * torch.sin(theta), zero, zero], dim=-1)

    def input_matrix(self, x: Tensor) -> Tensor:
        """g(x): u1 drives θ, u2 drives v; x (..., 4) -> (..., 4, 2)."""
        g = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        g[2, 0] = 1.0
        g[3, 1] = 1.0
        return g.expand(*x.shape[:-1], 4, 2)

    def barrier(self, x: Tensor) -> Tensor:
        """b_j = |p - c_j|² - R_j² for every obstacle; x (..., 4) -> (..., J)."""
        x = self.check_state(x)
        c = self._centres.to(x)
        d = x[..., None, :2] - c
        return (d * d).sum(-1) - self._radii.to(x) ** 2

    def _single(self, j: int) -> _CircleBarrier:
        return _CircleBarrier(*self.obstacles[j])

    # ---------------------------------------------------------------------- task
    def goal_point(self, goal: Tensor) -> Tensor:
        """Destination (goal_x, y_ref + dst); goal (..., 1) -> (..., 2)."""
        goal = self.check_goal(goal)
        gx = torch.full_like(goal, self.goal_x)
        return torch.cat([gx, self.y_ref + goal], dim=-1)

    def goal_distance(self, x: Tensor, goal: Tensor) -> Tensor:
        """Distance from (px, py) to the destination; -> (...)."""
        x = self.check_state(x)
        return torch.linalg.vector_norm(x[..., :2] - self.goal_point(goal).to(x), dim=-1)

    @property
    def goal_range(self) -> tuple[tuple[float], tuple[float]]:
        """``((dst_low,), (dst_high,))``: the ``dst_range`` of :meth:`sample_goals`."""
        return (self.dst_range[0],), (self.dst_range[1],)

    def initial_state(self, n: int = 1, *, generator: torch.Generator | None = None) -> Tensor:
        """The paper's start state repeated, (n, 4); ``generator`` is unused (fixed start)."""
        n = self._check_count(n)
        return self._tensor(self.start).expand(n, 4).clone()

    def sample_goals(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """Dst drawn uniformly from ``dst_range``, (n, 1)."""
        n = self._check_count(n)
        lo, hi = self.dst_range
        r = torch.rand(n, 1, generator=generator, dtype=self.dtype,
                       device="cpu" if generator is None else generator.device)
        return (lo + (hi - lo) * r).to(self.device)

    def goal_grid(self, n: int) -> Tensor:
        """N evenly spaced dst over ``dst_range`` (ends included), (n, 1)."""
        n = self._check_count(n)
        lo, hi = self.dst_range
        return torch.linspace(lo, hi, n, dtype=self.dtype, device=self.device).unsqueeze(-1)
