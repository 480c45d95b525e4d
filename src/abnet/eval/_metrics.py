"""Closed-loop metrics of the paper (Appendix B, "Metrics used in all the tables").

All functions take tensors whose first dimension is time ``T`` and second the run index ``N``
(``N = 100`` in the paper), and reduce over runs with the population standard deviation
(``ddof = 0``, as ``numpy.std``), which is what the tables report.

SAFETY, CONSER. and the crash rate are all computed from one series: ``b`` at the control
steps and at every integrator sub-step (Appendix B: the minimum over time), so a table can
never show ``SAFETY >= 0`` beside a crash. A run whose states, controls or barrier values
became non-finite has *diverged*: it counts as a crash, its minimum is ``-inf`` (so SAFETY
of a batch holding it is ``-inf``, never a number ``>= 0``), and the diverged fraction is
reported on its own.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

__all__ = [
    "ClosedLoopMetrics",
    "closed_loop_metrics",
    "control_mse",
    "control_uncertainty",
    "crash_rate",
    "diverged_runs",
    "min_barrier",
    "noise_spread",
]


def _check(name: str, value: Tensor, ndim: int, what: str) -> None:
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.ndim != ndim:
        raise ValueError(f"{name} must have shape {what}, got shape {tuple(value.shape)}")


def min_barrier(barrier: Tensor) -> Tensor:
    """Per-run minimum of the safety function over time, ``min_t b(x(t))``.

    Args:
        barrier: ``(T, N)`` values ``b(x(t))`` of run ``k`` at time ``t``; with several
            constraints pass ``(T, N, J)`` and the minimum is also taken over ``j``.

    Returns:
        ``(N,)`` the minimum of each run (NaN where the run holds a NaN value).
    """
    if not isinstance(barrier, Tensor):
        raise TypeError(f"barrier must be a torch.Tensor, got {type(barrier).__name__}")
    if barrier.ndim not in (2, 3):
        raise ValueError(f"barrier must have shape (T, N) or (T, N, J), got {tuple(barrier.shape)}")
    if barrier.ndim == 3:
        barrier = barrier.amin(dim=-1)
    return barrier.amin(dim=0)


def control_mse(controls: Tensor, labels: Tensor) -> Tensor:
    """Mean squared error of closed-loop controls against the time-aligned test labels.

    The controls of run ``k`` at step ``t`` are compared with the expert label of the
    test trajectory at the same step ``t`` (as the authors' evaluation does); the error is
    averaged over time and control components.

    Args:
        controls: ``(T, N, q)`` closed-loop controls of ``N`` runs.
        labels: ``(T, q)`` labels of the test trajectory (or ``(T, N, q)``).

    Returns:
        ``(N,)`` the MSE of each run.
    """
    _check("controls", controls, 3, "(T, N, q)")
    if labels.ndim == 2:
        labels = labels.unsqueeze(1)
    t, q = controls.shape[0], controls.shape[-1]
    if labels.ndim != 3 or labels.shape[0] != t or labels.shape[-1] != q:
        raise ValueError(
            f"labels must have shape (T, q) = ({t}, {q}) "
            f"or (T, N, q), got {tuple(labels.shape)}"
        )
    return (controls - labels.to(controls)).square().mean(dim=(0, 2))


def control_uncertainty(controls: Tensor) -> Tensor:
    """``u_i`` UNCERTAINTY: the mean over time of the standard deviation over runs.

    Args:
        controls: ``(T, N, q)`` closed-loop controls of ``N`` runs.

    Returns:
        ``(q,)`` one value per control component ``u_i``.
    """
    _check("controls", controls, 3, "(T, N, q)")
    return controls.std(dim=1, correction=0).mean(dim=0)


def noise_spread(controls: Tensor, repeats: int) -> Tensor:
    """The spread of the controls that the input noise alone causes, on fixed scenarios.

    The runs come in groups of ``repeats`` consecutive copies of one scenario (same start,
    same world) that differ only in their noise draws (``closed_loop_driving(...,
    repeats=R)``): run ``k`` is copy ``k % repeats`` of scenario ``k // repeats``. The
    spread is the ``u_i`` UNCERTAINTY taken within each group: the standard deviation
    (population) over the copies, averaged over time and scenarios. Over all runs
    (:func:`control_uncertainty`) the uncertainty mixes it with the spread over scenarios.

    Args:
        controls: ``(T, G * repeats, q)`` closed-loop controls of ``G`` scenarios.
        repeats: copies per scenario, ``>= 1``, a divisor of the run count.

    Returns:
        ``(q,)`` one value per control component (0 for runs that do not depend on the
        noise; NaN where a run's control is NaN).
    """
    _check("controls", controls, 3, "(T, N, q)")
    n = controls.shape[1]
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1 or n % repeats:
        raise ValueError(f"repeats must be a positive int that divides the N = {n} runs of "
                         f"controls (T, N, q) = {tuple(controls.shape)}, got {repeats!r}")
    groups = controls.unflatten(1, (n // repeats, repeats))  # (T, G, R, q)
    return groups.std(dim=2, correction=0).mean(dim=(0, 1))


def crash_rate(run_min_barrier: Tensor) -> float:
    """Fraction of runs whose safety function went negative at any time.

    A NaN minimum (a run that diverged) counts as a crash: only ``b >= 0`` is safe.

    Args:
        run_min_barrier: ``(N,)`` per-run minimum of ``b`` (sub-steps of the integrator
            included, so that a crash between two control steps counts).

    Returns:
        The fraction in ``[0, 1]``.
    """
    _check("run_min_barrier", run_min_barrier, 1, "(N,)")
    return float((~(run_min_barrier >= 0)).double().mean())


def diverged_runs(*series: Tensor | None) -> Tensor:
    """Which runs hold a non-finite value (NaN or +-inf) in any of the given series.

    Args:
        *series: tensors whose first dimension is time and second the run index, e.g.
            ``(T + 1, N, n)`` states, ``(T, N, q)`` controls, ``(T + 1, N, J)`` barrier
            values; ``None`` entries are skipped. All must have the same ``N``.

    Returns:
        ``(N,)`` bool, ``True`` for a run that diverged.
    """
    out = None
    for i, value in enumerate(series):
        if value is None:
            continue
        if not isinstance(value, Tensor):
            raise TypeError(f"series {i} must be a torch.Tensor, got {type(value).__name__}")
        if value.ndim < 2:
            raise ValueError(f"series {i} must have shape (T, N, ...), got {tuple(value.shape)}")
        finite = torch.isfinite(value)
        while finite.ndim > 2:
            finite = finite.all(dim=-1)
        bad = ~finite.all(dim=0)
        if out is not None and bad.shape != out.shape:
            raise ValueError(
                f"every series must hold the same number of runs N = {out.shape[0]}, series "
                f"{i} has shape {tuple(value.shape)}"
            )
        out = bad if out is None else out | bad
    if out is None:
        raise ValueError("diverged_runs needs at least one (T, N, ...) tensor")
    return out


@dataclass(frozen=True)
class ClosedLoopMetrics:
    """The metrics of Tables 1 and 2 (plus crash and goal rates).

    Attributes:
        mse: mean over runs of the per-run control MSE.
        mse_std: standard deviation over runs of the per-run control MSE.
        safety: SAFETY, ``min_k min_t b(x(t))`` over the control steps and the integrator
            sub-steps; non-negative means no run was unsafe; ``-inf`` when a run diverged.
        conservativeness_mean: CONSER. mean, ``mean_k min_t b(x(t))`` (same series).
        conservativeness_std: CONSER. std, ``std_k min_t b(x(t))`` (same series).
        uncertainty: ``u_i`` UNCERTAINTY for each control, ``mean_t std_k u_i(t)``.
        crash_rate: fraction of runs with some ``b < 0`` (sub-steps included) or that
            diverged; ``crash_rate == 0`` exactly when ``safety >= 0``.
        diverged_rate: fraction of runs whose states, controls or ``b`` became non-finite
            (counted in ``crash_rate`` too).
        goal_rate: fraction of runs that reached the goal, or ``None`` when not measured.
        runs: number of runs ``N``.
    """

    mse: float
    mse_std: float
    safety: float
    conservativeness_mean: float
    conservativeness_std: float
    uncertainty: tuple[float, ...]
    crash_rate: float
    diverged_rate: float
    goal_rate: float | None
    runs: int

    def to_dict(self) -> dict[str, object]:
        """Flat dictionary with ``u1_uncertainty``, ``u2_uncertainty``, ... keys (for JSON)."""
        out = asdict(self)
        for i, value in enumerate(out.pop("uncertainty"), start=1):
            out[f"u{i}_uncertainty"] = value
        return out


def closed_loop_metrics(
    controls: Tensor,
    labels: Tensor,
    barrier: Tensor,
    *,
    substep_barrier: Tensor | None = None,
    reached: Tensor | None = None,
    states: Tensor | None = None,
) -> ClosedLoopMetrics:
    """Compute all metrics of Appendix B from a batch of closed-loop runs.

    Args:
        controls: ``(T, N, q)`` applied controls.
        labels: ``(T, q)`` labels of the test trajectory, time aligned with ``controls``.
        barrier: ``(T + 1, N)`` (or ``(T + 1, N, J)``) ``b(x(t))`` at the control steps,
            initial state included.
        substep_barrier: optional ``(T, N)`` (or ``(T, N, J)``) minimum of ``b`` over the
            integrator sub-steps of each control step; when given, SAFETY, CONSER. and the
            crash rate all take the minimum over both series (crashes between steps count).
        reached: optional ``(N,)`` bool, whether each run reached its goal (a diverged run
            never counts as having reached it).
        states: optional ``(T + 1, N, n)`` states; a non-finite entry marks the run diverged
            (as do non-finite controls or barrier values).

    Returns:
        A :class:`ClosedLoopMetrics`.
    """
    mse = control_mse(controls, labels)
    run_min = min_barrier(barrier)
    if substep_barrier is not None:
        low = min_barrier(substep_barrier)
        if low.shape != run_min.shape:
            raise ValueError(
                f"substep_barrier must hold N = {run_min.shape[0]} runs like barrier, got "
                f"shape {tuple(substep_barrier.shape)}"
            )
        run_min = torch.minimum(run_min, low)
    if reached is not None and reached.shape != run_min.shape:
        raise ValueError(
            f"reached must have shape {tuple(run_min.shape)}, got {tuple(reached.shape)}"
        )
    if states is not None and (states.ndim != 3 or states.shape[1] != run_min.shape[0]):
        raise ValueError(
            f"states must have shape (T + 1, N, n) with N = {run_min.shape[0]}, got "
            f"{tuple(states.shape)}"
        )
    diverged = diverged_runs(states, controls, barrier, substep_barrier)
    run_min = torch.where(diverged, torch.full_like(run_min, -math.inf), run_min)
    if reached is not None:
        reached = reached.bool() & ~diverged
    return ClosedLoopMetrics(
        mse=float(mse.mean()),
        mse_std=float(mse.std(correction=0)),
        safety=float(run_min.min()),
        conservativeness_mean=float(run_min.mean()),
        conservativeness_std=float(run_min.std(correction=0)),
        uncertainty=tuple(float(v) for v in control_uncertainty(controls)),
        crash_rate=crash_rate(run_min),
        diverged_rate=float(diverged.double().mean()),
        goal_rate=None if reached is None else float(reached.double().mean()),
        runs=int(controls.shape[1]),
    )
