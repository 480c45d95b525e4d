"""Closed-loop tests of the driving models (Appendix B.3, Tables 3 and 4).

All ``N`` runs are simulated as one batch: at every step the camera frames are rendered,
perturbed by one noise draw for the whole model (one camera; or one draw per member, the
paper's protocol, with ``shared_noise=False``), the model (LSTM state carried over the steps)
gives the controls, and the simulator advances. Metrics: CRASH, PASS
(:func:`abnet.envs.driving.driving_metrics`), SAFETY, CONSER. and the ``u_i`` UNCERTAINTY
(:mod:`abnet.eval` metric helpers).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..checkpoint import atomic_write_text, load_driving_model
from ..data._noise import check_level
from ..envs.driving import DrivingConfig, obstacle_barrier
from ..models import DrivingModel
from ..nn import FAILURES
from ..tasks import DRIVING, DrivingTask
from ._closed_loop import seeded_rollout
from ._metrics import control_uncertainty, crash_rate, diverged_runs

__all__ = ["DrivingEvalResult", "closed_loop_driving", "evaluate_driving", "image_noise"]


def image_noise(frames: Tensor, level: float, copies: int,
                generator: torch.Generator | None = None, *, shared: bool = True) -> Tensor:
    """Noisy copies of camera frames: uniform ``±level`` of the value range, clamped to [0, 1].

    Appendix B.3 ablation: "random noise (50% magnitude of the image values)"; frames are in
    ``[0, 1]``, so ``level = 0.5`` adds ``U(-0.5, 0.5)`` to every pixel.

    Args:
        frames: ``(N, 3, H, W)`` in ``[0, 1]``.
        level: noise magnitude as a fraction of the value range (``>= 0``).
        copies: members that each receive a copy.
        generator: random generator.
        shared: one draw for all copies (one camera, the default); ``False``: one per copy.

    Returns:
        ``(copies, N, 3, H, W)``.
    """
    check_level(level)
    if level == 0:
        return frames.unsqueeze(0).expand(copies, *frames.shape)
    draws = 1 if shared else copies
    at = frames.device if generator is None else generator.device  # drawn there, then moved
    u = torch.rand((draws, *frames.shape), generator=generator, dtype=frames.dtype, device=at)
    u = u.to(frames.device)
    noisy = (frames.unsqueeze(0) + level * (2.0 * u - 1.0)).clamp(0.0, 1.0)
    return noisy.expand(copies, *frames.shape) if draws != copies else noisy


@dataclass
class DrivingEvalResult:
    """Closed-loop runs of one model and their metrics.

    Attributes:
        metrics: JSON-ready metrics (``crash_rate``, ``pass_rate``, ``diverged_rate``
            (runs whose state, control or barrier became non-finite: counted as crashes, never
            as passes, with SAFETY ``-inf``), ``safety``,
            ``conservativeness_mean``, ``conservativeness_std``, ``u1_uncertainty``,
            ``u2_uncertainty``, ``off_road_rate`` (runs whose car centre left the road,
            ``|d|`` above half the road width, at some step), ``min_edge_distance`` (the
            smallest distance of the car centre from a road edge over all runs and steps,
            negative off the road), ``runs``, ``steps``, ``noise``, ``noise_draws`` (independent
            image-noise draws per step: 1 for shared noise or one shared CNN trunk, else one
            per member), ``seconds``, ...). Models whose fused control carries a
            certificate (BNet and the ABNets: :class:`abnet.nn.Certificate`, checked at
            every control step; a step counts under the first condition it fails) add
            ``certified_rate`` (runs whose every step held),
            ``outside_c_rate`` (runs with a step outside an intermediate set,
            ``ψ_{j,i} < 0``: the HOCBF no longer keeps ``b >= 0`` there) and
            ``relaxed_rate`` (runs with an infeasible, relaxed QP); ``None`` for the others.
        states: ``(T + 1, N, 5)`` trajectories.
        controls: ``(T, N, 2)`` applied controls.
        min_barrier: ``(T, N)`` obstacle barrier minimum over each step's substeps.
        obstacle: ``(N, 2)`` obstacle ``(s0, d0)`` of each run.
        frames: ``(T, 3, H, W)`` clean frames of run 0 (when recorded), else ``None``.
    """

    metrics: dict[str, Any]
    states: Tensor
    controls: Tensor
    min_barrier: Tensor
    obstacle: Tensor
    frames: Tensor | None = None


def closed_loop_driving(
    model: DrivingModel,
    *,
    runs: int = 100,
    noise: float = 0.0,
    seed: int = 0,
    steps: int | None = None,
    env_config: DrivingConfig | None = None,
    shared_noise: bool = True,
    record_frames: bool = False,
    progress: bool = False,
    repeats: int = 1,
    task: DrivingTask = DRIVING,
) -> DrivingEvalResult:
    """Run ``runs`` closed-loop episodes of ``model`` as one batch.

    Args:
        model: a :class:`DrivingModel`.
        runs: number of runs ``N`` (the paper: 100).
        noise: image noise level (fraction of the value range; Table 4 uses 0.5).
        seed: seed of the scenarios, of the noise and of MC-dropout masks.
        steps: control steps per run (default: the env's ``steps``).
        env_config: scenario distribution (default :class:`DrivingConfig`).
        shared_noise: one noise draw per step for the whole model (one camera, the
            default); ``False``: one draw per member (the paper's protocol; a model on one
            shared CNN trunk still takes one image copy, so one draw).
        record_frames: keep run 0's clean frames (for the GIF).
        progress: tqdm bar.
        repeats: run each of ``runs / repeats`` drawn scenarios (and initial states)
            ``repeats`` times in a row, the copies differing only in their image noise: the
            spread of the controls within a group of copies is what the noise alone causes
            (``benchmarks/driving_noise_spread.py``). ``runs`` must be a multiple of it.
        task: the :class:`abnet.tasks.DrivingTask` whose simulator and outcomes are used.

    Returns:
        A :class:`DrivingEvalResult`. A run whose state, control or barrier becomes
        non-finite is simulated on with those values (camera and model see its last finite
        state) and counted as diverged: a crash, never a pass.
    """
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs must be a positive int, got {runs!r}")
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1 or runs % repeats:
        raise ValueError(f"repeats must be a positive int that divides runs = {runs}, got "
                         f"{repeats!r}")
    if not isinstance(task, DrivingTask):
        raise TypeError(f"task must be an abnet.tasks.DrivingTask, got {type(task).__name__}")
    if not isinstance(shared_noise, bool):
        raise TypeError(f"shared_noise must be a bool, got {type(shared_noise).__name__}")
    env = task.make_env(env_config)
    steps = env.config.steps if steps is None else steps
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    x, scenario = env.reset(runs // repeats, seed=seed)
    if repeats > 1:
        copy = torch.arange(runs // repeats, device=x.device).repeat_interleave(repeats)
        x, scenario = x[copy], scenario.index(copy)
        env.scenario = scenario
    generator = torch.Generator().manual_seed(seed + 7919)
    model.eval()
    frames_rec, failed, state = [], [], [None]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=f"closed loop {model.kind}", leave=False)

    def act(seen: Tensor, t: int) -> Tensor:
        frames = env.render(seen)  # (N, 3, H, W)
        if record_frames:
            frames_rec.append(frames[0])
        copies = image_noise(frames, noise, model.input_copies, generator, shared=shared_noise)
        out = model(copies.unsqueeze(2), seen.unsqueeze(1), scenario, state[0])
        state[0] = out.state  # the LSTM's, carried over the steps
        if out.info is not None and out.info.certificate is not None:
            failed.append(out.info.certificate.failed)
        if bar is not None:
            bar.update()
        return out.u[:, 0]

    t0 = time.perf_counter()
    states_t, controls_t, lows_t = seeded_rollout(env, x, act, steps, seed)
    lows_t = lows_t[..., 0]
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    outcome = task.outcomes(states_t, lows_t, scenario.obstacle, margin=env.config.pass_margin)
    run_min = outcome.min_barrier  # min_t b over steps and substeps, initial state included
    # A run with a non-finite state, control or barrier diverged: a crash, never a pass.
    diverged = diverged_runs(states_t, controls_t, lows_t)
    run_min = torch.where(diverged, torch.full_like(run_min, -math.inf), run_min)
    passed = outcome.passed & ~diverged
    unc = control_uncertainty(controls_t)
    step_b = obstacle_barrier(states_t.transpose(0, 1), scenario.obstacle).transpose(0, 1)
    step_b = torch.where(diverged, torch.full_like(step_b, -math.inf), step_b)
    # distance of the car's centre from the nearer road edge (< 0: off the road)
    edge = 0.5 * scenario.road.width.to(states_t.dtype) - states_t[..., 1].abs()  # (T+1, N)
    edge = torch.where(diverged, torch.full_like(edge, -math.inf), edge)
    metrics = {
        "model": model.kind, "label": task.models[model.kind][0], "members": model.members,
        "crash_rate": crash_rate(run_min), "pass_rate": float(passed.float().mean()),
        "diverged_rate": float(diverged.double().mean()),
        "safety": float(run_min.min()),
        "conservativeness_mean": float(run_min.mean()),
        "conservativeness_std": float(run_min.std(correction=0)),
        "u1_uncertainty": float(unc[0]), "u2_uncertainty": float(unc[1]),
        "safety_at_steps": float(step_b.amin()),
        "off_road_rate": float((edge.amin(0) < 0).double().mean()),
        "min_edge_distance": float(edge.amin()),
        **_certificate_rates(failed, steps),
        "runs": runs, "steps": steps, "noise": float(noise), "shared_noise": bool(shared_noise),
        # independent noise draws per step: a model on one shared CNN trunk takes one image
        # copy, so its heads all see the same draw whatever shared_noise says
        "noise_draws": 1 if shared_noise or noise == 0 else model.input_copies,
        "seed": seed, "seconds": seconds,
    }
    obstacle = torch.stack([scenario.obstacle.s0, scenario.obstacle.d0], -1)
    return DrivingEvalResult(metrics, states_t, controls_t, lows_t, obstacle,
                             torch.stack(frames_rec) if record_frames else None)


def _certificate_rates(failed: list[Tensor], steps: int) -> dict[str, float | None]:
    """Per-run rates of the per-step certificate failures (see :class:`DrivingEvalResult`)."""
    if len(failed) != steps:  # no certificate (E2E, DFB, BNet-UP's per-member branches)
        return {"certified_rate": None, "outside_c_rate": None, "relaxed_rate": None}
    codes = torch.stack(failed)  # (T, N) index into FAILURES
    return {
        "certified_rate": float((codes == 0).all(0).double().mean()),
        "outside_c_rate": float((codes == FAILURES.index("psi")).any(0).double().mean()),
        "relaxed_rate": float((codes == FAILURES.index("qp")).any(0).double().mean()),
    }


def evaluate_driving(
    checkpoint: str | os.PathLike[str] | DrivingModel,
    *,
    runs: int = 100,
    noise: float = 0.0,
    seed: int = 0,
    steps: int | None = None,
    shared_noise: bool = True,
    json_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> DrivingEvalResult:
    """``abnet eval driving --checkpoint DIR --runs 100 --noise 0.5 --json OUT.json``.

    Args:
        checkpoint: a checkpoint folder / file of :func:`abnet.train.train_driving`, or a
            model.
        runs: closed-loop runs.
        noise: image noise level (fraction of the value range).
        seed: scenario and noise seed.
        steps: steps per run (default 100).
        shared_noise: one noise draw per step for the whole model (default); ``False``: one
            per member.
        json_path: write the metrics here as JSON.
        progress: tqdm bar.

    Returns:
        A :class:`DrivingEvalResult`.
    """
    if isinstance(checkpoint, DrivingModel):
        model, source = checkpoint, None
    else:
        model, _ = load_driving_model(checkpoint)
        source = str(checkpoint)
    result = closed_loop_driving(model, runs=runs, noise=noise, seed=seed, steps=steps,
                                 shared_noise=shared_noise, progress=progress)
    result.metrics["checkpoint"] = source
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(result.metrics, indent=2) + "\n")
    return result
