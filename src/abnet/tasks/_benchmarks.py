"""The paper's three benchmarks: their tables' rows, the paper's numbers, full and quick plans."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from ..data._dataset import check_explore
from ..data._noise import check_noise_draws
from ..models import DRIVING_MODELS
from ._paper import DRIVING_PAPER, PAPER_TABLES, TABLE_ROWS

__all__ = ["BENCHMARKS", "Benchmark", "DrivingPlan", "ReproducePlan", "StressTest",
           "driving_plan", "plan_for"]

# Training jobs start in this order (the longest first, so that a pool's workers finish
# together): per-step times of the full manipulator plan, benchmarks/manipulator_scale.py.
ROBOT_TRAIN_ORDER = ("ABNet-100", "BNet-UP", "ABNet-10-sc", "ABNet-10", "E2Es-DR", "BNet",
                  "E2Es-MCD", "E2E", "DFB")



def _floats(value: Any, name: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of numbers or None, got {value!r}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be a non-empty sequence of finite numbers, got {value!r}")
    return out


@dataclass(frozen=True)
class StressTest:
    """A second closed-loop test of a reproduction's models, in a setting harder than the table's.

    Every model is tested as in the table (same runs, seed, overtime and goal tolerance) with
    what this changes. The barrier models' QPs read the constraints of the changed
    environment (``task.hocbf(env)``: the true ``b(x)``, as a deployed BarrierNet is given
    them); the other models see only their observation, as in training. The reference
    trajectory (labels of the MSE) is the task's expert run in the changed setting.

    Attributes:
        name: the setting in words, the title of its table (``"obstacle radius 6 -> 8"``).
        env: constructor settings of the test environment that differ from the task's
            (``task.make_env(**env)``), e.g. ``{"obstacles": ((40, 15, 8),)}``; as many
            constraints as the training environment's.
        noise: input noise level of the test (the plan's ``noise`` when ``None``), in the
            table's mode (uniform) and with its draws (the plan's ``noise_draws``).
        goal: ``(goal_dim,)`` destination of the runs; ``None``: the nominal test's.
        start: ``(state_dim,)`` start state of the runs; ``None``: the nominal test's.
    """

    name: str
    env: dict[str, Any] = field(default_factory=dict)
    noise: float | None = None
    goal: tuple[float, ...] | None = None
    start: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"name must be a non-empty str, got {self.name!r}")
        if not isinstance(self.env, dict) or not all(isinstance(k, str) for k in self.env):
            raise ValueError(f"env must be a dict of constructor settings, got {self.env!r}")
        noise = self.noise
        if noise is not None and (isinstance(noise, bool) or not isinstance(noise, (int, float))
                                  or not math.isfinite(noise) or noise < 0):
            raise ValueError(f"noise must be a finite number >= 0 or None, got {noise!r}")
        object.__setattr__(self, "goal", _floats(self.goal, "goal"))
        object.__setattr__(self, "start", _floats(self.start, "start"))


# The stress test of the 2D-robot plans, chosen by benchmarks/demo_stress.py (twelve
# candidates on the quick plan's models of seed 0, confirmed on seed 1; the note
# docs/notes/2026-12-22-demo-stress.md): the obstacle's radius grows from 6 to 8. The
# unconstrained models, which learned to pass the radius-6 obstacle, crashed in every run;
# the barrier models, whose HOCBF reads the radius-8 b(x), in none.
ROBOT2D_STRESS = StressTest("obstacle radius 6 -> 8", env={"obstacles": ((40.0, 15.0, 8.0),)})


@dataclass(frozen=True)
class ReproducePlan:
    """Sizes of a reproduction run.

    Attributes:
        trajectories: expert trajectories generated for training (when no data is given).
        test_trajectories: trajectories generated for the test set (one is the reference).
        epochs: training epochs of every model.
        runs: closed-loop runs per model.
        heads: ``{table label: heads}``.
        scalable_heads: head counts of the scalable-training curve (prefixes of ABNet-10-sc).
        noise: input noise of the tests.
        noise_draws: the noise process of every row: ``"shared"`` (default), one draw per
            step for the whole model (a robot has one sensor), or ``"per-member"``, one draw
            per head / ensemble member / dropout sample (the paper's protocol). It is part of
            the evaluations' cache key, not of the trainings'.
        explore: exploration noise of the generated training data (see
            :func:`abnet.experts.generate_dataset`; the test trajectories never explore).
        batch_size: training mini-batch. The full manipulator plan uses the authors' 128
            (their released manipulator training script; their 2D-robot script uses 64).
            The ``--quick`` plans keep 64: on their few samples 128 halves the optimiser
            steps, and measured (``abnet reproduce manipulator --quick``, seed 0) E2E then
            reached the goal in 6% of the runs instead of 100% and DFB in 3% instead of 100%.
        solo: table labels trained first, one at a time, on the torch threads of all the
            training workers, before the others train in the pool (with more than one
            worker). The full manipulator plan trains ABNet-100 so: its step is 100 MLPs'
            batched products, 1.4-1.8x faster on 2 threads than on 1, while beside another
            job on its own core it ran 1.4x slower than alone (BENCHMARKS.md, section 3).
        fused_adam: train with torch's fused Adam kernel (:class:`abnet.train.TrainConfig`).
            The full manipulator plan does (ABNet-100's 8.9 M parameters; with torch >= 2.4,
            whose fused kernel runs on CPU); the other plans keep the default kernel, with
            which their recorded tables were made.
        stress: a second test of every model after the table's (:class:`StressTest`),
            printed as a second table named after its setting; ``None``: none. The 2D-robot
            plans grow the obstacle's radius from 6 to 8; the manipulator plans have none.
    """

    trajectories: int
    test_trajectories: int
    epochs: int
    runs: int
    heads: dict[str, int]
    scalable_heads: tuple[int, ...]
    noise: float = 0.1
    explore: float = 0.1
    batch_size: int = 64
    # (how the run executes, not a size: no "reduced from the paper's setting" note)
    solo: tuple[str, ...] = field(default=(), metadata={"reduction": False})
    fused_adam: bool = field(default=False, metadata={"reduction": False})
    stress: StressTest | None = field(default=None, metadata={"reduction": False})
    noise_draws: str = field(default="shared", metadata={"reduction": False})

    def __post_init__(self) -> None:
        check_noise_draws(self.noise_draws)


_PAPER_EPOCHS = {"robot2d": 20, "manipulator": 10}  # Appendix B
# torch's fused Adam runs on CPU from 2.4 (the package supports >= 2.2)
_FUSED_ADAM_ON_CPU = torch.__version__ >= (2, 4)  # (a TorchVersion: compares as versions)
_PAPER_TRAJ = {"robot2d": 100, "manipulator": 1000}
_AUTHORS_BATCH = {"robot2d": 64, "manipulator": 128}  # their released training scripts


def plan_for(task: str, quick: bool) -> ReproducePlan:
    """The paper's sizes, or the reduced ``--quick`` ones (about 10 min on 2 CPU cores)."""
    heads = {label: h for label, _, h in TABLE_ROWS}
    full = ReproducePlan(
        trajectories=_PAPER_TRAJ[task], test_trajectories=5, epochs=_PAPER_EPOCHS[task],
        runs=100, heads=heads, scalable_heads=(1, 2, 5, 10), batch_size=_AUTHORS_BATCH[task],
        stress=ROBOT2D_STRESS if task == "robot2d" else None,
    )
    if not quick:
        if task == "manipulator":
            return replace(full, solo=("ABNet-100",), fused_adam=_FUSED_ADAM_ON_CPU)
        return full
    if task == "robot2d":
        return replace(full, trajectories=50, test_trajectories=3, epochs=10, batch_size=64)
    return replace(full, trajectories=30, test_trajectories=3, epochs=5, batch_size=64)


# Training jobs start in this order (the longest first, so a pool's workers finish together):
# --quick times on 2 cores, BNet-UP and E2Es-DR train one CNN per member.
DRIVING_TRAIN_ORDER = ("bnet-up", "e2e-dr", "abnet", "abnet-att", "e2e-mcd", "dfb", "bnet", "v-e2e",
                  "abnet-sc")



DRIVING_ORDER = ("v-e2e", "e2e-mcd", "e2e-dr", "dfb", "bnet", "bnet-up", "abnet", "abnet-att",
          "abnet-sc")


@dataclass(frozen=True)
class DrivingPlan:
    """Sizes of a driving reproduction.

    Attributes:
        episodes: NMPC training episodes.
        steps: steps per training episode.
        explore: exploration noise of the generated episodes (see
            :func:`abnet.data.generate_driving_dataset`; the closed-loop tests never explore).
        epochs: training epochs (the paper: 5).
        seq_len: frames per training window (the authors: 32).
        batch_size: windows per batch (the authors: 64 on a GPU; 4 here, the training loop's
            default, for enough optimiser steps per epoch on a CPU; 2 in the ``--quick``
            plan, see :func:`driving_plan`).
        runs: closed-loop runs per model and noise level (the paper: 100).
        eval_steps: steps per closed-loop run.
        members: ``{kind: members}``.
        noises: ``(Table 3 noise, Table 4 noise)``.
        curve_heads: head counts of the head-scaling curve (sub-ABNets of ABNet-sc).
        options: ``{kind: DrivingModelConfig fields}`` of the trained models (e.g.
            ``{"abnet": {"trunk": "shared"}}``); a kind not named gets the model defaults.
        noise_draws: the image-noise process of every row: ``"shared"`` (default), one draw
            per step for the whole model (one camera), or ``"per-member"``, one draw per
            member (the paper's protocol; an ABNet on one shared CNN trunk still takes one
            image copy, so one draw, as its ``noise_draws`` metric records).
        spread: ``(scenarios, repeats)`` of the noise-spread test at Table 4's noise: each of
            ``scenarios`` scenarios run ``repeats`` times, the copies differing only in their
            noise draws; Table 4's "noise spread" columns are
            :func:`abnet.eval.noise_spread` of those runs (the spread over noise on a fixed
            scenario, apart from the spread over scenarios of the u_i UNCERTAINTY).
            ``(0, 0)``: not measured. Its cost is that of ``scenarios * repeats`` closed-loop
            runs per model (measured in :func:`driving_plan`: about 9 minutes of one core for
            the full plan's nine models at 10 x 10; ``--quick``'s 5 x 4 about one).
    """

    episodes: int = 200
    steps: int = 100
    explore: float = 0.0
    epochs: int = 5
    seq_len: int = 32
    batch_size: int = 4
    runs: int = 100
    eval_steps: int = 100
    members: dict[str, int] = field(default_factory=lambda: {
        k: v[1] for k, v in DRIVING_MODELS.items()})
    noises: tuple[float, float] = (0.0, 0.5)
    curve_heads: tuple[int, ...] = (1, 2, 5, 10, 20)
    options: dict[str, dict[str, Any]] = field(default_factory=dict)
    noise_draws: str = field(default="shared", metadata={"reduction": False})
    spread: tuple[int, int] = (10, 10)

    def __post_init__(self) -> None:
        for name in ("episodes", "steps", "epochs", "seq_len", "batch_size", "runs",
                     "eval_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        check_explore(self.explore)
        for name in ("members", "options"):
            unknown = sorted(set(getattr(self, name)) - set(DRIVING_MODELS))
            if unknown:
                raise ValueError(f"{name} names unknown kind(s) {unknown}; kinds are "
                                 f"{', '.join(DRIVING_MODELS)}")
        check_noise_draws(self.noise_draws)
        spread = self.spread
        if (not isinstance(spread, tuple) or len(spread) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in spread)
                or not (spread == (0, 0) or (spread[0] >= 1 and spread[1] >= 2))):
            raise ValueError(f"spread must be a tuple (scenarios >= 1, repeats >= 2), or (0, 0) "
                             f"for no noise-spread test, got {spread!r}")


def driving_plan(quick: bool) -> DrivingPlan:
    """The full plan or the ``--quick`` one.

    Full: 200 NMPC episodes x 100 steps, 5 epochs of windows of 32 frames (the authors'
    length) in batches of 4, the paper's member counts, 100 closed-loop runs of 100 steps per
    model and table.

    ``--quick``: 60 episodes x 100 steps, 5 epochs in batches of 2 windows, 3 members for the
    ensembles E2Es-MCD, E2Es-DR and BNet-UP (the ABNets keep their 10 heads), and the same 100
    closed-loop runs of 100 steps per table. Batches of 2 give the 54 training episodes 420
    optimiser steps in 5 epochs instead of 210, for about the same compute (the cost is per
    frame). With 210 steps the models were not trained to the end and the result depended on
    the seed: BNet's held-out δ* R² was 0.86, 0.90, 0.35 and 0.77 for seeds 0-3 at batch 4,
    0.88, 0.92, 0.89 and 0.88 at batch 2 (the weak seed reached 0.80 with 10 epochs at batch 4).

    Cost of the closed-loop tests, measured with 2 threads on a shared, loaded 2-core machine
    (seconds per step of 100 runs at 50% noise, untrained models): rendering the 100 frames
    0.8; V-E2E 0.85, E2Es-DR (3) 2.0, BNet-UP (3) 2.6, BNet 3.8, ABNet (10 heads) 5.7 with a
    CNN per head and 1.9 on one shared trunk. The nine models' two tables of 100 x 100 steps
    then take about an hour with per-head CNNs and about 40 minutes with shared ABNet trunks,
    the head-scaling curve 10 to 40 minutes more, training (5 epochs of 5,400 frames, about
    330 frames/s per CNN forward + backward on one thread) 5 to 15 minutes: ``--quick`` at
    100 runs does not end within 15 minutes on 2 cores until the closed-loop step (rendering
    and the QPs) is several times faster.

    The noise-spread test (``spread``, Table 4's "noise spread" columns) costs
    ``scenarios * repeats`` closed-loop runs per model. Measured on untrained models, one
    torch thread, the shared 2-core machine, 100 steps at 50% noise, one draw per step for the
    whole model: the full plan's 10 x 10 took V-E2E 11 s, DFB 16, BNet 16, ABNet 21 (one
    trunk), ABNet-att 25, E2Es-DR (10 CNNs) 69, BNet-UP (10) 78 and E2Es-MCD (10 dropout
    samples) 250 s, about 9 minutes of one core for the nine models (ABNet-sc estimated as
    ABNet + ABNet-att), 4-5 minutes of wall time on 2 workers. ``--quick`` measures 5 x 4
    (20 runs): 4-16 s per model with its 3-member ensembles (E2Es-MCD 16 s), about a minute
    for the nine.
    """
    full = DrivingPlan()
    if not quick:
        return full
    members = dict(full.members)
    members.update({"e2e-mcd": 3, "e2e-dr": 3, "bnet-up": 3})
    return replace(full, episodes=60, steps=100, epochs=5, batch_size=2, runs=100,
                   eval_steps=100, members=members, spread=(5, 4))


@dataclass(frozen=True)
class Benchmark:
    """What reproducing one of the paper's tables needs to know.

    Attributes:
        name: ``"robot2d"``, ``"manipulator"`` or ``"driving"``.
        plan: ``quick -> plan``: the full sizes, or the reduced ``--quick`` ones.
        paper: the paper's numbers, ``{table row: {metric: value}}`` (driving: per table).
        rows: the table rows in the paper's order (labels; driving: model kinds).
        train_order: the rows' training jobs, the longest first (so that a pool's workers
            finish together).
    """

    name: str
    plan: Callable[[bool], Any]
    paper: dict[str, Any]
    rows: tuple[str, ...]
    train_order: tuple[str, ...]


BENCHMARKS: dict[str, Benchmark] = {
    name: Benchmark(name, lambda quick, name=name: plan_for(name, quick), PAPER_TABLES[name],
                    tuple(r[0] for r in TABLE_ROWS), ROBOT_TRAIN_ORDER)
    for name in ("robot2d", "manipulator")
}
BENCHMARKS["driving"] = Benchmark("driving", driving_plan, DRIVING_PAPER, DRIVING_ORDER,
                                  DRIVING_TRAIN_ORDER)
