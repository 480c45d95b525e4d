"""Closed-loop tests under input noise (Sec. 4.1-4.2): N runs simulated as one batch."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..data import NormStats, ReferenceTrajectory
from ..data._noise import InputNoise
from ..envs import BatchedEnv
from ._filter import InputFilter
from ._metrics import ClosedLoopMetrics, closed_loop_metrics

__all__ = ["ClosedLoopResult", "evaluate", "seeded_rollout"]


def seeded_rollout(
    env: Any, x0: Tensor, act: Callable[[Tensor, int], Tensor], steps: int, seed: int,
    **step_options: Any,
) -> tuple[Tensor, Tensor, Tensor]:
    """``env.rollout`` of the closed loop ``u_t = act(x_t, t)``, the one of every task.

    The model sees each run's last finite state (so that one diverged run cannot stop the
    batch: its non-finite values are simulated on and counted by the metrics), and the
    global torch generator (e.g. MC-dropout masks) is seeded with ``seed`` and restored
    after: a run does not depend on what the process did before.

    Returns:
        ``env.rollout``'s ``(states (T + 1, N, n), controls (T, N, q), min_barrier (T, N, J))``.
    """
    seen = [x0]

    def control(x: Tensor, t: int) -> Tensor:
        x = torch.where(torch.isfinite(x).all(dim=-1, keepdim=True), x, seen[0])
        seen[0] = x
        return act(x, t)

    # (CUDA's generators too once CUDA is in use: a model there draws its dropout from them)
    cuda = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.no_grad(), torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        return env.rollout(x0, control, steps, **step_options)


@dataclass(frozen=True)
class ClosedLoopResult:
    """Trajectories and metrics of a batch of closed-loop runs.

    ``T`` is the compared horizon (``settings["steps"]``, the labelled steps of the MSE and
    uncertainty) and ``T'`` the whole run (``settings["run_steps"]``, ``T`` plus the
    overtime), over which safety and the goal are measured.

    Attributes:
        metrics: the Appendix B metrics.
        states: ``(T' + 1, N, n)`` states, initial state included.
        controls: ``(T', N, q)`` applied controls.
        barrier: ``(T' + 1, N, J)`` ``b_j(x(t))`` at the control steps.
        substep_barrier: ``(T', N, J)`` min of ``b_j`` over each step's integrator sub-steps.
        labels: ``(T, q)`` the test trajectory's labels.
        reference_states: ``(T, n)`` the test trajectory's expert states.
        goal_distance: ``(N,)`` closest approach of each run to its goal.
        seconds: wall time of the simulation.
        settings: JSON-ready description of the test (noise, runs, steps, trajectory,
            ``reference_step_error``: median gap between the expert's next state and one
            simulator step from its state with its label; near 0 means time-aligned labels).
    """

    metrics: ClosedLoopMetrics
    states: Tensor
    controls: Tensor
    barrier: Tensor
    substep_barrier: Tensor
    labels: Tensor
    reference_states: Tensor
    goal_distance: Tensor
    seconds: float
    settings: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """Metrics and settings as a flat JSON-ready dictionary."""
        return {**self.metrics.to_dict(), **self.settings, "seconds": self.seconds}


def _reference_step_error(
    env: BatchedEnv, test: ReferenceTrajectory, substeps: int
) -> float | None:
    """Median one-step gap between the expert states and this simulator driven by the labels.

    About 0 when the test trajectory is a zero-order-hold rollout of ``env`` at its ``dt``
    (then the closed-loop steps are time aligned with the labels); large for subsampled
    files (e.g. the authors' train/valid split, which removed every tenth row).
    """
    states = test.states.to(env.dtype)
    if states.shape[0] < 2:
        return None
    nxt, _ = env.step(states[:-1], test.labels[:-1].to(env.dtype), substeps=substeps)
    gap = torch.linalg.vector_norm(nxt - states[1:], dim=-1)
    return float(gap.median())


def evaluate(
    policy: Any,
    env: BatchedEnv,
    test: ReferenceTrajectory,
    stats: NormStats,
    *,
    runs: int = 100,
    noise: InputNoise | None = None,
    seed: int = 0,
    steps: int | None = None,
    substeps: int = 4,
    goal_tol: float = 1.0,
    overtime: float = 0.0,
    hocbf: Any | None = None,
    input_filter: InputFilter | None = None,
) -> ClosedLoopResult:
    """Run a model in closed loop from the test trajectory's start, ``runs`` times at once.

    At every step each run's observation ``env.observation(x, goal)`` is normalised with
    ``stats`` and perturbed by ``noise``: one draw per step for the whole model (a sensor;
    ``noise.shared``, the default), or one per member (head, ensemble member, dropout sample;
    ``policy.input_copies`` of them) with ``InputNoise(shared=False)``, the paper's protocol.
    The model's HOCBF sees the true state. The controls are compared with
    the test trajectory's labels at the same step (as in the authors' evaluation).

    Args:
        policy: an :class:`abnet.models.Policy` (``policy(x, z)`` with ``z`` of shape
            ``(input_copies, N, d)``).
        env: the task's simulator.
        test: the reference trajectory (start state, goal, labels).
        stats: the normalisation statistics of the model's training data.
        runs: number of runs ``N`` (100 in the paper).
        noise: input noise; default ``InputNoise()`` (uniform, 10% of the input magnitude,
            one draw per step for the whole model).
        seed: seed of the noise (and of MC-dropout masks).
        steps: closed-loop steps; default the length of the test trajectory.
        substeps: integrator sub-steps per step (SAFETY, CONSER. and the crash rate check
            ``b`` at each).
        goal_tol: a run reached its goal if it came within this distance of it.
        overtime: extra run time after the compared horizon, as a fraction of it (0 stops
            with the labels).
        hocbf: the constraints the model's QPs use in this test instead of its own
            (``policy(x, z, hocbf=hocbf)``), e.g. ``task.hocbf(env)`` of an ``env`` whose
            obstacles differ from the training env's; ``None``: the model's own.
        input_filter: an :class:`InputFilter` run on every member's noisy input over the
            steps of each run (a low-pass ahead of the model); ``None``: each step's input
            as drawn.

    Returns:
        A :class:`ClosedLoopResult`. A run whose state, control or ``b`` becomes non-finite
        (e.g. a model that outputs NaN) keeps being simulated with those values (the model
        sees its last finite state, so that one such run cannot stop the batch); the metrics
        count it as diverged and crashed (see :func:`closed_loop_metrics`).
    """
    noise = InputNoise() if noise is None else noise
    if not isinstance(noise, InputNoise):
        raise TypeError(f"noise must be an InputNoise (or None), got {type(noise).__name__}")
    if input_filter is not None and not isinstance(input_filter, InputFilter):
        raise TypeError(f"input_filter must be an InputFilter (or None), got "
                        f"{type(input_filter).__name__}")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs must be a positive int, got {runs!r}")
    labels = test.labels.to(env.dtype)
    horizon = labels.shape[0] if steps is None else steps
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= len(labels):
        raise ValueError(f"steps must be an int in [1, {len(labels)}] (the test trajectory's "
                         f"length), got {steps!r}")
    labels = labels[:horizon]
    if isinstance(overtime, bool) or not isinstance(overtime, (int, float)) or not (
        0.0 <= float(overtime) <= 10.0
    ):
        raise ValueError(f"overtime must be a number in [0, 10], got {overtime!r}")
    if isinstance(goal_tol, bool) or not isinstance(goal_tol, (int, float)) or not (
        0.0 < float(goal_tol) < math.inf
    ):
        raise ValueError(f"goal_tol must be a finite number > 0, got {goal_tol!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ValueError(f"seed must be an int in [0, 2**63), got {seed!r}")
    if not isinstance(stats, NormStats):
        raise TypeError(f"stats must be the NormStats the policy was trained with, got "
                        f"{type(stats).__name__}")
    run_steps = horizon + math.ceil(float(overtime) * horizon)
    param = next(policy.parameters())
    dtype, device = param.dtype, param.device
    copies = int(getattr(policy, "input_copies", 1))
    generator = torch.Generator().manual_seed(seed)
    mean, std = stats.mean.to(env.dtype), stats.std.to(env.dtype)
    x0 = test.x0.to(env.dtype).expand(runs, -1).clone()
    goal = test.goal.to(env.dtype).expand(runs, -1)

    filtered: list[Tensor] = []  # the filter's state: the last filtered input
    applied: list[Tensor] = []  # the last control (a predictive filter moves by it)
    n_state = x0.shape[-1]
    if input_filter is not None and input_filter.predict and not torch.equal(
            env.observation(x0[:1], goal[:1])[..., :n_state], x0[:1]):
        raise ValueError("input_filter with predict=True needs an observation that begins "
                         "with the state (env.observation(x, goal)[..., :n] == x)")

    def predicted(previous: Tensor) -> Tensor:
        """The previous filtered input, its state moved one step under the applied control."""
        c, n = previous.shape[0], previous.shape[1]
        raw = previous.to(env.dtype) * std + mean
        x_hat = raw[..., :n_state].reshape(c * n, n_state)
        u = applied[0].to(env.dtype).expand(c, -1, -1).reshape(c * n, -1)
        x_next, _ = env.step(x_hat, u, substeps=substeps)
        obs = env.observation(x_next.view(c, n, n_state), raw[..., n_state:])
        return ((obs - mean) / std).to(previous.dtype)

    def control(x: Tensor, t: int) -> Tensor:
        z = noise.apply(env.observation(x, goal), mean, std, copies, generator)
        z = z.to(dtype=dtype, device=device)
        if noise.level != 0 and not bool(torch.isfinite(z).all()):
            raise ValueError(
                f"noise level {noise.level!r} makes the model input non-finite in {dtype} at "
                f"step {t} although the observation is finite; use a smaller noise level"
            )
        if input_filter is not None:
            previous = filtered[0] if filtered else None  # (None at a run's first step)
            if previous is not None and input_filter.predict:
                previous = predicted(previous)
            z = input_filter.step(previous, z)
            filtered[:] = [z]
        x_in = x.to(dtype=dtype, device=device)
        u = policy(x_in, z) if hocbf is None else policy(x_in, z, hocbf=hocbf)
        u = u.to(dtype=env.dtype, device=x.device)
        applied[:] = [u]
        return u

    was_training = policy.training
    policy.eval()
    started = time.perf_counter()
    try:
        states, controls, low = seeded_rollout(env, x0, control, run_steps, seed,
                                               substeps=substeps)
    finally:
        policy.train(was_training)
    seconds = time.perf_counter() - started
    barrier = env.barrier(states)
    distance = env.goal_distance(states, goal.unsqueeze(0)).amin(dim=0)
    metrics = closed_loop_metrics(
        controls[:horizon], labels, barrier, substep_barrier=low,
        reached=distance <= goal_tol, states=states,
    )
    settings = {
        **noise.describe(),
        **({} if input_filter is None else input_filter.describe()),
        "reference_step_error": _reference_step_error(env, test, substeps),
        "noise_members": "shared" if noise.shared else "per member",
        "input_copies": copies,
        "runs": runs,
        "steps": horizon,
        "run_steps": run_steps,
        "substeps": substeps,
        "seed": seed,
        "goal_tol": goal_tol,
        "test_trajectory": int(test.trajectory_id),
        "test_goal": test.goal.tolist(),
    }
    return ClosedLoopResult(
        metrics=metrics, states=states, controls=controls, barrier=barrier,
        substep_barrier=low, labels=labels, reference_states=test.states[:horizon],
        goal_distance=distance, seconds=seconds, settings=settings,
    )
