"""The batched simulator protocol shared by every environment, and fixed-step RK4.

An environment simulates N runs at once: states ``x`` are ``(N, n)`` tensors and controls
``u`` are ``(N, q)`` tensors (any leading shape works, the last dim is the state or control).
It exposes the control-affine system (paper eq. 2) and the safety constraints (eqs. 3-5) that
the HOCBF layers and experts are built from, so the simulator and the safety filter can never
disagree about the dynamics.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..cbf import ControlAffineSystem, SafetyConstraint

__all__ = ["BatchedEnv", "StepInfo", "rk4_step"]


def rk4_step(
    dynamics: Callable[[Tensor, Tensor], Tensor], x: Tensor, u: Tensor, h: float
) -> Tensor:
    """One classical Runge-Kutta 4 step of ẋ = dynamics(x, u) with u held constant.

    Args:
        dynamics: (x (..., n), u (..., q)) -> ẋ (..., n).
        x: states (..., n).
        u: controls (..., q), constant over the step (zero-order hold).
        h: step length.

    Returns:
        The states after one step, (..., n).
    """
    k1 = dynamics(x, u)
    k2 = dynamics(x + 0.5 * h * k1, u)
    k3 = dynamics(x + 0.5 * h * k2, u)
    k4 = dynamics(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@dataclass(frozen=True)
class StepInfo:
    """What :meth:`BatchedEnv.step` measured during one sampling interval.

    Attributes:
        barrier: b_j at the new states, (..., J).
        min_barrier: min of b_j over the ``substeps`` RK4 sub-step end points of the interval
            (the new state included), (..., J); it is <= ``barrier`` and exposes safety
            violations between samples (the inter-sampling effect). NaN where the run
            diverged.
        diverged: (...,) bool, ``True`` where the run's state, control, new state or some
            sub-step's b_j is non-finite (NaN or +-inf). Such a run is not safe, whatever
            ``min_barrier`` says (``NaN < 0`` is False). Left out, it is derived from
            ``barrier`` and ``min_barrier``.
    """

    barrier: Tensor
    min_barrier: Tensor
    diverged: Tensor | None = None

    def __post_init__(self) -> None:
        if self.diverged is None:
            finite = torch.isfinite(self.barrier).all(dim=-1)
            finite &= torch.isfinite(self.min_barrier).all(dim=-1)
            object.__setattr__(self, "diverged", ~finite)


def _shape(value: object) -> object:
    return tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__


class BatchedEnv(abc.ABC):
    """Base class of the batched torch simulators.

    Subclasses set ``name``, ``state_dim``, ``control_dim``, ``goal_dim``, ``obs_dim`` and
    implement :meth:`drift`, :meth:`input_matrix`, :meth:`barrier`, :meth:`observation`,
    :meth:`initial_state`, :meth:`sample_goals` and :meth:`goal_distance`, and may bound
    their goals by :attr:`goal_range`. The constraints returned by :attr:`constraints`
    evaluate the same functions as :meth:`barrier`, one per obstacle.

    Args:
        dt: sampling time of :meth:`step` [s] (the paper uses 0.1).
        dtype: floating dtype of the tensors this env creates (float64 by default).
        device: device of the tensors this env creates.
    """

    name: str = "env"
    state_dim: int
    control_dim: int
    goal_dim: int
    obs_dim: int

    def __init__(
        self,
        *,
        dt: float = 0.1,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0:
            raise ValueError(f"dt must be a positive float, received {dt!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, received {dtype!r}")
        self.dt = float(dt)
        self.dtype = dtype
        self.device = torch.device("cpu" if device is None else device)
        self._system = ControlAffineSystem(
            self.drift, self.input_matrix, state_dim=self.state_dim, control_dim=self.control_dim
        )

    # ---------------------------------------------------------------- model (subclasses)
    @abc.abstractmethod
    def drift(self, x: Tensor) -> Tensor:
        """f(x) of eq. (2); x (..., n) -> (..., n)."""

    @abc.abstractmethod
    def input_matrix(self, x: Tensor) -> Tensor:
        """g(x) of eq. (2); x (..., n) -> (..., n, q)."""

    @abc.abstractmethod
    def barrier(self, x: Tensor) -> Tensor:
        """Safety functions b_j(x) of every obstacle; x (..., n) -> (..., J)."""

    @property
    @abc.abstractmethod
    def constraints(self) -> list[SafetyConstraint]:
        """One :class:`~abnet.cbf.SafetyConstraint` per obstacle (the columns of barrier)."""

    @abc.abstractmethod
    def observation(self, x: Tensor, goal: Tensor) -> Tensor:
        """Model input z from states (..., n) and goals (..., goal_dim) -> (..., obs_dim)."""

    @abc.abstractmethod
    def initial_state(self, n: int = 1, *, generator: torch.Generator | None = None) -> Tensor:
        """Start states (n, state_dim)."""

    @abc.abstractmethod
    def sample_goals(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """Goals drawn uniformly from the env's goal range, (n, goal_dim)."""

    @abc.abstractmethod
    def goal_distance(self, x: Tensor, goal: Tensor) -> Tensor:
        """Euclidean distance of the controlled point to its goal, (...)."""

    # ------------------------------------------------------------------------ common
    @property
    def system(self) -> ControlAffineSystem:
        """The control-affine system ẋ = f(x) + g(x) u simulated by :meth:`step`."""
        return self._system

    @property
    def goal_columns(self) -> list[int]:
        """Columns of :meth:`observation` that hold the goal (the last ``goal_dim``)."""
        return list(range(self.obs_dim - self.goal_dim, self.obs_dim))

    def settings(self) -> dict[str, object]:
        """Constructor settings as JSON-serialisable values (stored in dataset metadata)."""
        return {"dt": self.dt}

    @property
    def goal_range(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(low, high)``, each ``goal_dim`` floats: the box :meth:`sample_goals` draws from.

        The Gymnasium wrapper refuses goals far outside it (see :class:`~abnet.envs.GymEnv`).
        The default is unbounded, for envs whose goals have no natural range.
        """
        inf = float("inf")
        return (-inf,) * self.goal_dim, (inf,) * self.goal_dim

    @property
    def num_constraints(self) -> int:
        """J, the number of safety constraints."""
        return len(self.constraints)

    @property
    def control_bounds(self) -> tuple[Tensor, Tensor]:
        """(u_min, u_max), each (q,): the action box of the Gymnasium wrapper."""
        lo, hi = self._control_bounds()
        return (
            torch.as_tensor(lo, dtype=self.dtype, device=self.device),
            torch.as_tensor(hi, dtype=self.dtype, device=self.device),
        )

    def _control_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        inf = float("inf")
        return (-inf,) * self.control_dim, (inf,) * self.control_dim

    def dynamics(self, x: Tensor, u: Tensor) -> Tensor:
        """ẋ = f(x) + g(x) u; x (..., n), u (..., q) -> (..., n)."""
        return self._system.dynamics(x, u)

    def check_state(self, x: object, name: str = "x") -> Tensor:
        """Return x if it is a floating tensor of shape (..., state_dim), else raise."""
        return self._check(x, self.state_dim, name, "state_dim")

    def check_control(self, u: object, name: str = "u") -> Tensor:
        """Return u if it is a floating tensor of shape (..., control_dim), else raise."""
        return self._check(u, self.control_dim, name, "control_dim")

    def check_goal(self, goal: object, name: str = "goal") -> Tensor:
        """Return goal if it is a floating tensor of shape (..., goal_dim), else raise."""
        return self._check(goal, self.goal_dim, name, "goal_dim")

    @staticmethod
    def _check(value: object, dim: int, name: str, what: str) -> Tensor:
        if not isinstance(value, Tensor) or not value.is_floating_point():
            raise TypeError(
                f"{name} must be a floating-point tensor of shape (..., {dim}), received "
                f"{value.dtype if isinstance(value, Tensor) else type(value).__name__}"
            )
        if value.ndim < 1 or value.shape[-1] != dim:
            raise ValueError(
                f"{name} must have shape (..., {dim}) ({what}), received {_shape(value)}"
            )
        return value

    @staticmethod
    def _check_count(n: object, name: str = "n") -> int:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{name} must be a positive int, received {n!r}")
        return n

    def step(self, x: Tensor, u: Tensor, *, substeps: int = 1) -> tuple[Tensor, StepInfo]:
        """Advance every run by one sampling interval ``dt`` with u held constant.

        The interval is integrated by ``substeps`` classical RK4 steps of length
        ``dt / substeps``; b_j is evaluated at each sub-step end point so that
        ``info.min_barrier`` measures safety between samples.

        Non-finite states or controls are not refused (one diverged run must not stop a
        batch of runs): they propagate, and ``info.diverged`` flags the runs concerned.

        Args:
            x: states (..., n).
            u: controls (..., q), broadcast against x.
            substeps: RK4 steps per interval, >= 1.

        Returns:
            ``(x_next, info)`` with x_next (..., n) and a :class:`StepInfo`.
        """
        x = self.check_state(x)
        u = self.check_control(u)
        try:
            batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        except RuntimeError:
            raise ValueError(
                f"u's leading shape must broadcast against x's, received x {tuple(x.shape)} "
                f"and u {tuple(u.shape)}"
            ) from None
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be a positive int, received {substeps!r}")
        bad = ~(torch.isfinite(x).all(dim=-1) & torch.isfinite(u).all(dim=-1))
        h = self.dt / substeps
        lowest = None
        for _ in range(substeps):
            x = rk4_step(self.dynamics, x, u, h)
            b = self.barrier(x)
            lowest = b if lowest is None else torch.minimum(lowest, b)
            bad = bad | ~torch.isfinite(b).all(dim=-1)
        bad = (bad | ~torch.isfinite(x).all(dim=-1)).expand(batch)
        return x, StepInfo(barrier=b, min_barrier=lowest, diverged=bad)

    def rollout(
        self,
        x0: Tensor,
        policy: Callable[[Tensor, int], Tensor],
        steps: int,
        *,
        substeps: int = 1,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Simulate ``steps`` intervals in closed loop with ``u_t = policy(x_t, t)``.

        Args:
            x0: start states (N, n).
            policy: (x (N, n), t) -> u (N, q).
            steps: number of intervals T.
            substeps: RK4 sub-steps per interval (see :meth:`step`).

        Returns:
            ``(states, controls, min_barrier)``: states (T + 1, N, n) including x0, controls
            (T, N, q), and the per-interval minimum of b over sub-steps (T, N, J).
        """
        x = self.check_state(x0, "x0")
        steps = self._check_count(steps, "steps")
        states, controls, lows = [x], [], []
        for t in range(steps):
            u = self.check_control(policy(x, t), "policy output")
            x, info = self.step(x, u, substeps=substeps)
            states.append(x)
            controls.append(u)
            lows.append(info.min_barrier)
        return torch.stack(states), torch.stack(controls), torch.stack(lows)

    def _tensor(self, values: object) -> Tensor:
        return torch.as_tensor(values, dtype=self.dtype, device=self.device)


class ObstacleGoalEnv(BatchedEnv):
    """A :class:`BatchedEnv` whose model input is (state, goal), with circular obstacles.

    Subclasses fill ``self._constraints`` (one :class:`~abnet.cbf.SafetyConstraint` per
    obstacle) and ``self.u_max`` (symmetric action bounds) in ``__init__``.
    """

    _constraints: list[SafetyConstraint]
    u_max: tuple[float, ...]

    @property
    def constraints(self) -> list[SafetyConstraint]:
        """One relative-degree-2 :class:`~abnet.cbf.SafetyConstraint` per obstacle."""
        return list(self._constraints)

    def _control_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return tuple(-bound for bound in self.u_max), self.u_max

    def observation(self, x: Tensor, goal: Tensor) -> Tensor:
        """Model input (state, goal); x (..., n), goal (..., goal_dim) -> (..., n + goal_dim)."""
        x = self.check_state(x)
        goal = self.check_goal(goal)
        batch = x.shape[:-1]
        if batch != goal.shape[:-1]:
            batch = torch.broadcast_shapes(batch, goal.shape[:-1])
        return torch.cat([x.expand(*batch, self.state_dim),
                          goal.to(x).expand(*batch, self.goal_dim)], dim=-1)
