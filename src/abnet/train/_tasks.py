"""The benchmark tasks of Sec. 4.1-4.2: env, network sizes (Appendix B) and model HOCBF."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..cbf import HOCBF
from ..envs import BatchedEnv, Manipulator, Robot2D

__all__ = ["TASKS", "Task", "get_task"]


@dataclass(frozen=True)
class Task:
    """A benchmark task.

    Attributes:
        name: ``"robot2d"`` or ``"manipulator"``.
        make_env: builds the batched simulator with the paper's settings.
        hidden: hidden layer sizes of every model's MLP (Appendix B: robot
            ``[5, 128, 32, 32, 2]``, manipulator ``[6, 128, 256, 128, 128, 32, 32, 2]``).
        goal_tol: distance to the goal under which a closed-loop run counts as arrived.
        control_names: names of ``u_1, u_2`` for tables and plots.
        overtime: closed-loop tests run this fraction longer than the test trajectory's
            labels (for the goal and safety metrics; see :func:`abnet.eval.evaluate`).
    """

    name: str
    make_env: Callable[[], BatchedEnv]
    hidden: tuple[int, ...]
    goal_tol: float
    control_names: tuple[str, ...]
    overtime: float = 0.5

    def hocbf(self, env: BatchedEnv, *, bounds: bool = False) -> HOCBF:
        """The HOCBF of the models' QPs (eq. 7) on the env's system and constraints.

        Linear class-K functions and, by default, no control bounds: like the expert's
        labelling QP and the authors' BarrierNets, so that every head's QP is feasible
        wherever ``L_g psi != 0`` (Theorem 3.1 needs feasibility).

        Args:
            env: the task's simulator.
            bounds: add the env's control box ``U`` as QP rows.
        """
        kwargs: dict[str, Any] = {}
        if bounds:
            lo, hi = env.control_bounds
            if all(math.isfinite(float(v)) for v in (*lo.tolist(), *hi.tolist())):
                kwargs = {"u_min": lo, "u_max": hi}
        return HOCBF(env.system, env.constraints, class_k="linear", **kwargs)


TASKS: dict[str, Task] = {
    "robot2d": Task("robot2d", Robot2D, (128, 32, 32), 2.0, ("angular speed", "acceleration")),
    "manipulator": Task(
        "manipulator", Manipulator, (128, 256, 128, 128, 32, 32), 0.2,
        ("joint 1 acceleration", "joint 2 acceleration"),
    ),
}


def get_task(name: str) -> Task:
    """The task called ``name``; the error lists the valid names."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {name!r}")
    return TASKS[name]
