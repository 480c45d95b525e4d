"""A task: what :func:`abnet.train.train` and :func:`abnet.eval.evaluate` need to know of a robot.

The paper's state-input benchmarks (Sec. 4.1-4.2) are two instances; a user's own robot is a
third, made from a :class:`~abnet.envs.BatchedEnv` (dynamics f, g and barrier functions) and
an expert (see ``docs/your_own_task.md``), then registered so that checkpoints find it again.
The driving benchmark (Sec. 4.3) is a :class:`~abnet.tasks.DrivingTask` in the same registry.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..cbf import HOCBF
from ..envs import BatchedEnv, Manipulator, Robot2D
from ._driving import DRIVING, DrivingTask

__all__ = ["TASKS", "Task", "get_task", "register_task", "robot_task"]


@dataclass(frozen=True)
class Task:
    """A benchmark task.

    Attributes:
        name: ``"robot2d"`` or ``"manipulator"``.
        make_env: builds the batched simulator with the paper's settings.
        hidden: hidden layer sizes of every model's MLP (Appendix B: robot
            ``[5, 128, 32, 32, 2]``, manipulator ``[6, 128, 256, 128, 128, 32, 32, 2]``).
        goal_tol: distance to the goal under which a closed-loop run counts as arrived.
        overtime: closed-loop tests run this fraction longer than the test trajectory's
            labels (for the goal and safety metrics; see :func:`abnet.eval.evaluate`).
        expert: ``env -> CBFQPExpert`` that labels generated data; ``None``: the env's
            default expert (robot2d and manipulator have one).
        steps: steps of a generated trajectory; ``None``: the env's default (Appendix B).
    """

    name: str
    make_env: Callable[[], BatchedEnv]
    hidden: tuple[int, ...]
    goal_tol: float
    overtime: float = 0.5
    expert: Callable[[BatchedEnv], Any] | None = None
    steps: int | None = None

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
        # (the robot envs' f, g and b are pure functions of the state: batch-1 terms traced)
        return HOCBF(env.system, env.constraints, class_k="linear", trace=True, **kwargs)


TASKS: dict[str, Task | DrivingTask] = {
    "robot2d": Task("robot2d", Robot2D, (128, 32, 32), 2.0),
    "manipulator": Task("manipulator", Manipulator, (128, 256, 128, 128, 32, 32), 0.2),
    "driving": DRIVING,
}


def get_task(name: str) -> Task | DrivingTask:
    """The task called ``name``; the error lists the valid names."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {name!r} (a task of "
                         "your own must be registered first: abnet.tasks.register_task)")
    return TASKS[name]


def robot_task(task: Task | DrivingTask | str) -> Task:
    """``task`` (or the task of that name) if it is a robot task; else a ``ValueError``."""
    task = get_task(task) if isinstance(task, str) else task
    if not isinstance(task, Task):
        raise ValueError(f"task must be a robot task ({', '.join(_robot_names())}), got "
                         f"{getattr(task, 'name', task)!r}: the driving task trains with "
                         "abnet.train.train_driving and is tested with "
                         "abnet.eval.closed_loop_driving")
    return task


def _robot_names() -> list[str]:
    return [name for name, task in TASKS.items() if isinstance(task, Task)]


def register_task(task: Task) -> Task:
    """Make ``task`` known by its name (:func:`abnet.train.load_policy` looks it up there).

    Registering the same task again is harmless; another task under a taken name is refused.

    Returns:
        ``task``.
    """
    if not isinstance(task, Task):
        raise TypeError(f"task must be an abnet.tasks.Task, got {type(task).__name__}")
    known = TASKS.get(task.name)
    if known is not None and known != task:
        raise ValueError(f"a different task is already registered as {task.name!r}")
    TASKS[task.name] = task
    return task
