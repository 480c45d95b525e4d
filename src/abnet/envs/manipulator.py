"""Safe two-link planar manipulation (paper Sec. 4.2 and Appendix B.2).

State ``x = (θ1, ω1, θ2, ω2)`` with absolute link angles θ1, θ2 (both measured from the x
axis, as in the paper's end-effector formula) and controls ``u = (u1, u2)``, the joint angular
accelerations, eq. (robot_mani): θ̇1 = ω1, ω̇1 = u1, θ̇2 = ω2, ω̇2 = u2. The end effector is at
p(x) = (l1 cos θ1 + l2 cos θ2, l1 sin θ1 + l2 sin θ2) and each circular obstacle j gives
b_j(x) = |p(x) - c_j|² - R_j² >= 0 (relative degree 2). The goal is an end-effector target
(goal_x, goal_y) and the model input is (θ1, ω1, θ2, ω2, goal_x, goal_y).

Defaults: l1 = l2 = 3 and one obstacle at (0, 7) with R = 4 (the authors' code). The start
and goal regions are those of the authors' trajectories: runs start at rest with the end
effector on the left, in x ∈ [-5.98, -3.17], y ∈ [0.39, 4.88], and go to goals on the right,
x ∈ [1.25, 5.58], y ∈ [1.01, 4.17], on the elbow branch θ2 >= θ1 (their start angles are
θ1 ∈ [1.63, 3.06], θ2 ∈ [1.68, 3.13]). Points of a region that the arm cannot reach or that
lie inside an obstacle are never drawn (rejection sampling), so a region may be a box that
overlaps the edge of the reachable disk |p| <= l1 + l2. A goal-reaching joint-space motion
sweeps θ1 through π/2, i.e. over the top, so the obstacle is in the way of every run and the
safe motion slides the end effector under it. The mirrored layout that earlier versions
used (start x ∈ [3.5, 5], goals x ∈ [-5, -3.5], y ∈ [0.5, 2] for both) is
:data:`MIRRORED_LAYOUT`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..cbf import SafetyConstraint
from ._base import ObstacleGoalEnv
from .robot2d import _obstacle_table

__all__ = ["AUTHORS_LAYOUT", "MIRRORED_LAYOUT", "Manipulator"]

# ((x_low, x_high), (y_low, y_high)) of the end-effector start and goal regions.
# start_angles: ((θ1 low, high), (θ2 low, high)) of the drawn start angles, or None to draw
# start points uniformly in start_box and solve the inverse kinematics.
AUTHORS_LAYOUT = {"start_box": ((-5.98, -3.17), (0.39, 4.88)),
                  "start_angles": ((1.63, 3.06), (1.68, 3.13)),
                  "goal_box": ((1.25, 5.58), (1.01, 4.17))}
MIRRORED_LAYOUT = {"start_box": ((3.5, 5.0), (0.5, 2.0)), "start_angles": None,
                   "goal_box": ((-5.0, -3.5), (0.5, 2.0))}
# Drawn points keep this distance from the edge of the reachable annulus (a fully stretched
# or folded arm is a kinematic singularity of the nominal controller).
_REACH_MARGIN = 0.05


def _box(value: object, name: str) -> tuple[tuple[float, float], tuple[float, float]]:
    try:
        (x0, x1), (y0, y1) = ((float(a), float(b)) for a, b in value)  # type: ignore[union-attr]
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{name} must be ((x_low, x_high), (y_low, y_high)), received {value!r}"
        ) from err
    if not (x0 <= x1 and y0 <= y1):
        raise ValueError(f"{name} must have low <= high on both axes, received {value!r}")
    return (x0, x1), (y0, y1)


@dataclass(frozen=True)
class _EndEffectorBarrier:
    """b(x) = |p(x) - c|² - r² of one obstacle, p(x) the end effector of links l1, l2.

    An object rather than a closure, so that the env pickles (vector envs, RL libraries).
    """

    l1: float
    l2: float
    cx: float
    cy: float
    r: float

    def __call__(self, x: Tensor) -> Tensor:
        px = self.l1 * torch.cos(x[..., 0]) + self.l2 * torch.cos(x[..., 2])
        py = self.l1 * torch.sin(x[..., 0]) + self.l2 * torch.sin(x[..., 2])
        return (px - self.cx) ** 2 + (py - self.cy) ** 2 - self.r * self.r


class Manipulator(ObstacleGoalEnv):
    """Batched two-link planar manipulator with circular obstacles (Appendix B.2).

    State (θ1, ω1, θ2, ω2), controls the joint accelerations; the model input is
    (θ1, ω1, θ2, ω2, goal_x, goal_y), the end-effector target.

    Args:
        l1: length of the first link.
        l2: length of the second link.
        obstacles: (x, y, R) of each circular obstacle; default (0, 7, 4).
        start_box: ((x_low, x_high), (y_low, y_high)) of the end-effector start positions
            (default :data:`AUTHORS_LAYOUT`); only its reachable, obstacle-free part is drawn.
        start_angles: ((θ1_low, θ1_high), (θ2_low, θ2_high)): draw start angles uniformly in
            this box and keep those whose end effector lies in the admissible part of
            ``start_box`` (the authors' starts); ``None`` draws the end-effector point in
            ``start_box`` and solves the inverse kinematics on the ``elbow`` branch.
        goal_box: ((x_low, x_high), (y_low, y_high)) of the end-effector goals, likewise.
        elbow: +1 or -1, the inverse-kinematics branch (sign of θ2 - θ1) used for starts and
            by the nominal controller of the expert.
        u_max: symmetric bounds (|u1|, |u2|) of the Gymnasium action box.
        dt: sampling time [s].
        dtype: dtype of created tensors (float64 by default).
        device: device of created tensors.

    Example:
        >>> env = Manipulator()
        >>> x = env.initial_state(2)
        >>> [round(v, 9) for v in env.end_effector(x)[0].tolist()]  # centre of the start box
        [4.25, 1.25]
    """

    name = "manipulator"
    state_dim = 4
    control_dim = 2
    goal_dim = 2
    obs_dim = 6

    def __init__(
        self,
        *,
        l1: float = 3.0,
        l2: float = 3.0,
        obstacles: Sequence[Sequence[float]] = ((0.0, 7.0, 4.0),),
        start_box: Sequence[Sequence[float]] = AUTHORS_LAYOUT["start_box"],
        start_angles: Sequence[Sequence[float]] | None = AUTHORS_LAYOUT["start_angles"],
        goal_box: Sequence[Sequence[float]] = AUTHORS_LAYOUT["goal_box"],
        elbow: int = 1,
        u_max: tuple[float, float] = (3.0, 3.0),
        dt: float = 0.1,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        if not (float(l1) > 0 and float(l2) > 0):
            raise ValueError(f"l1 and l2 must be positive, received l1={l1!r}, l2={l2!r}")
        if elbow not in (1, -1):
            raise ValueError(f"elbow must be 1 or -1, received {elbow!r}")
        if len(u_max) != 2 or any(not float(b) > 0 for b in u_max):
            raise ValueError(f"u_max must be two positive floats, received {u_max!r}")
        self.l1, self.l2 = float(l1), float(l2)
        self.obstacles = _obstacle_table(obstacles)
        self.start_box = _box(start_box, "start_box")
        self.goal_box = _box(goal_box, "goal_box")
        self.start_angles = None if start_angles is None else _box(start_angles, "start_angles")
        for name, box in (("start_box", self.start_box), ("goal_box", self.goal_box)):
            self._check_reachable(box, name)
        self.elbow = int(elbow)
        self.u_max = (float(u_max[0]), float(u_max[1]))
        super().__init__(dt=dt, dtype=dtype, device=device)
        self._centres = self._tensor([o[:2] for o in self.obstacles])
        self._radii = self._tensor([o[2] for o in self.obstacles])
        self._constraints = [
            SafetyConstraint(self._single(j), relative_degree=2, name=f"obstacle{j}")
            for j in range(len(self.obstacles))
        ]

    def _admissible(self, p: Tensor) -> Tensor:
        """Whether end-effector points p (..., 2) are reachable and outside every obstacle."""
        r = torch.linalg.vector_norm(p, dim=-1)
        ok = (r >= abs(self.l1 - self.l2) + _REACH_MARGIN) & (
            r <= self.l1 + self.l2 - _REACH_MARGIN
        )
        for cx, cy, radius in self.obstacles:
            ok &= (p[..., 0] - cx) ** 2 + (p[..., 1] - cy) ** 2 > radius * radius
        return ok

    def _box_grid(self, box: tuple[tuple[float, float], ...], k: int) -> Tensor:
        """Row-major k x k grid of a box, (k * k, 2)."""
        (x0, x1), (y0, y1) = box
        gx = torch.linspace(x0, x1, k, dtype=torch.float64, device="cpu")
        gy = torch.linspace(y0, y1, k, dtype=torch.float64, device="cpu")
        return torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1).reshape(-1, 2)

    def _check_reachable(self, box: tuple[tuple[float, float], ...], name: str) -> None:
        if not bool(self._admissible(self._box_grid(box, 41)).any()):
            raise ValueError(
                f"{name} {box} has no point inside the reachable annulus "
                f"{abs(self.l1 - self.l2)} <= |p| <= {self.l1 + self.l2} and outside the "
                f"obstacles {self.obstacles}"
            )

    def __repr__(self) -> str:
        return (
            f"Manipulator(l1={self.l1}, l2={self.l2}, obstacles={self.obstacles}, "
            f"start_box={self.start_box}, start_angles={self.start_angles}, "
            f"goal_box={self.goal_box}, elbow={self.elbow}, dt={self.dt})"
        )

    def settings(self) -> dict[str, object]:
        """The constructor arguments as plain Python values (for dataset metadata)."""
        return {
            "l1": self.l1,
            "l2": self.l2,
            "obstacles": [list(o) for o in self.obstacles],
            "start_box": [list(b) for b in self.start_box],
            "start_angles": None if self.start_angles is None else [
                list(b) for b in self.start_angles],
            "goal_box": [list(b) for b in self.goal_box],
            "elbow": self.elbow,
            "u_max": list(self.u_max),
            "dt": self.dt,
        }

    # --------------------------------------------------------------------- model
    def drift(self, x: Tensor) -> Tensor:
        """f(x) = (ω1, 0, ω2, 0); x (..., 4) -> (..., 4)."""
        zero = torch.zeros_like(x[..., 1])
        return torch.stack([x[..., 1], zero, x[..., 3], zero], dim=-1)

    def input_matrix(self, x: Tensor) -> Tensor:
        """g(x): u1 drives ω1, u2 drives ω2; x (..., 4) -> (..., 4, 2)."""
        g = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        g[1, 0] = 1.0
        g[3, 1] = 1.0
        return g.expand(*x.shape[:-1], 4, 2)

    def end_effector(self, x: Tensor) -> Tensor:
        """End-effector position p(x); x (..., 4) -> (..., 2)."""
        x = self.check_state(x)
        t1, t2 = x[..., 0], x[..., 2]
        px = self.l1 * torch.cos(t1) + self.l2 * torch.cos(t2)
        py = self.l1 * torch.sin(t1) + self.l2 * torch.sin(t2)
        return torch.stack([px, py], dim=-1)

    def inverse_kinematics(self, p: Tensor, elbow: int | None = None) -> Tensor:
        """Absolute joint angles (θ1, θ2) that put the end effector at p.

        Args:
            p: targets (..., 2); points outside the reachable annulus are projected onto it.
            elbow: branch, sign of θ2 - θ1 (default the env's ``elbow``).

        Returns:
            Angles (..., 2); θ1 in (-2π, 2π), θ2 = θ1 + q with q in [-π, π].
        """
        elbow = self.elbow if elbow is None else elbow
        if elbow not in (1, -1):
            raise ValueError(f"elbow must be 1 or -1, received {elbow!r}")
        p = self._check(p, 2, "p", "a 2D point")
        l1, l2 = self.l1, self.l2
        r2 = (p * p).sum(-1)
        c = ((r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0)
        q = elbow * torch.acos(c)
        t1 = torch.atan2(p[..., 1], p[..., 0]) - torch.atan2(
            l2 * torch.sin(q), l1 + l2 * torch.cos(q)
        )
        return torch.stack([t1, t1 + q], dim=-1)

    def barrier(self, x: Tensor) -> Tensor:
        """b_j = |p(x) - c_j|² - R_j² for every obstacle; x (..., 4) -> (..., J)."""
        d = self.end_effector(x)[..., None, :] - self._centres.to(x)
        return (d * d).sum(-1) - self._radii.to(x) ** 2

    def _single(self, j: int) -> _EndEffectorBarrier:
        return _EndEffectorBarrier(self.l1, self.l2, *self.obstacles[j])

    # ---------------------------------------------------------------------- task
    def goal_distance(self, x: Tensor, goal: Tensor) -> Tensor:
        """Distance of the end effector to the goal; -> (...)."""
        goal = self.check_goal(goal)
        return torch.linalg.vector_norm(self.end_effector(x) - goal.to(x), dim=-1)

    def _uniform_in(self, box, n: int, generator: torch.Generator | None) -> Tensor:
        """N points drawn uniformly from the admissible part of a box, (n, 2)."""
        lo = torch.tensor([box[0][0], box[1][0]], dtype=torch.float64, device="cpu")
        hi = torch.tensor([box[0][1], box[1][1]], dtype=torch.float64, device="cpu")
        kept: list[Tensor] = []
        count = 0
        while count < n:  # rejection sampling; the check in __init__ makes the set non-empty
            p = lo + (hi - lo) * torch.rand(2 * n, 2, generator=generator, dtype=torch.float64,
                                            device="cpu")
            p = p[self._admissible(p)]
            kept.append(p)
            count += p.shape[0]
        return torch.cat(kept)[:n].to(dtype=self.dtype, device=self.device)

    def _start_point_ok(self, p: Tensor) -> Tensor:
        (x0, x1), (y0, y1) = self.start_box
        inside = (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
        return inside & self._admissible(p)

    def _start_angles(self, n: int, generator: torch.Generator | None) -> Tensor:
        """(θ1, θ2) of n starts drawn from ``start_angles`` (see the class), (n, 2).

        Without a generator: the centre of ``start_angles`` when it is an admissible start,
        else the first admissible draw of a generator seeded with 0.
        """
        (a0, a1), (b0, b1) = self.start_angles
        lo = torch.tensor([a0, b0], dtype=torch.float64, device="cpu")
        hi = torch.tensor([a1, b1], dtype=torch.float64, device="cpu")

        def admissible(angles: Tensor) -> Tensor:
            zero = torch.zeros_like(angles[:, 0])
            x = torch.stack([angles[:, 0], zero, angles[:, 1], zero], -1)
            return self._start_point_ok(self.end_effector(x))

        centre = ((lo + hi) / 2).unsqueeze(0)
        if generator is None and bool(admissible(centre).all()):
            return centre.expand(n, 2)
        gen = torch.Generator().manual_seed(0) if generator is None else generator
        kept: list[Tensor] = []
        count = 0
        for _ in range(100):
            draw = lo + (hi - lo) * torch.rand(8 * n, 2, generator=gen, dtype=torch.float64,
                                               device="cpu")
            draw = draw[admissible(draw)]
            kept.append(draw)
            count += draw.shape[0]
            if count >= n:
                angles = torch.cat(kept)
                return angles[:n] if generator is not None else angles[:1].expand(n, 2)
        raise ValueError(
            f"start_angles {self.start_angles} put the end effector in the admissible part of "
            f"start_box {self.start_box} too rarely to draw {n} starts"
        )

    def initial_state(self, n: int = 1, *, generator: torch.Generator | None = None) -> Tensor:
        """Start states at rest, (n, 4).

        With ``start_angles``, the angles are drawn from it (see the class); without a
        generator every run starts at the centre of ``start_angles``. Otherwise the start
        points are drawn uniformly from the admissible part of ``start_box``, or, without a
        generator, are its admissible point nearest the box centre.
        """
        n = self._check_count(n)
        if self.start_angles is not None:
            angles = self._start_angles(n, generator).to(dtype=self.dtype, device=self.device)
        else:
            if generator is None:
                grid = self._box_grid(self.start_box, 41)
                grid = grid[self._admissible(grid)]
                centre = torch.tensor(
                    [sum(self.start_box[0]) / 2, sum(self.start_box[1]) / 2], dtype=torch.float64,
                    device="cpu",
                )
                best = grid[torch.linalg.vector_norm(grid - centre, dim=-1).argmin()]
                p = best.to(dtype=self.dtype, device=self.device).expand(n, 2)
            else:
                p = self._uniform_in(self.start_box, n, generator)
            angles = self.inverse_kinematics(p)
        zero = torch.zeros_like(angles[..., 0])
        return torch.stack([angles[..., 0], zero, angles[..., 1], zero], dim=-1)

    @property
    def goal_range(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``((x_low, y_low), (x_high, y_high))``: the ``goal_box`` of :meth:`sample_goals`."""
        (x0, x1), (y0, y1) = self.goal_box
        return (x0, y0), (x1, y1)

    def sample_goals(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """End-effector goals drawn uniformly from ``goal_box``, (n, 2)."""
        n = self._check_count(n)
        return self._uniform_in(self.goal_box, n, generator)

    def goal_grid(self, n: int) -> Tensor:
        """N admissible goals of a row-major k x k grid of ``goal_box``, (n, 2).

        k is the smallest size (from ceil(sqrt(n))) with at least n admissible points.
        """
        n = self._check_count(n)
        k = math.ceil(math.sqrt(n))
        while True:
            grid = self._box_grid(self.goal_box, k)
            grid = grid[self._admissible(grid)]
            if grid.shape[0] >= n:
                return grid[:n].to(dtype=self.dtype, device=self.device)
            k += 1
