"""The vision-based driving benchmark (Sec. 4.3) as a task: the pieces its pipeline reads."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..data import DrivingDataset, generate_driving_dataset
from ..envs.driving import DrivingEnv, driving_metrics
from ..models import DRIVING_MODELS, build_driving_model

__all__ = ["DRIVING", "DrivingTask"]


@dataclass(frozen=True)
class DrivingTask:
    """The driving benchmark, as training and the closed-loop tests build it.

    :func:`abnet.train.train_driving` and :func:`abnet.eval.closed_loop_driving` take it as
    ``task=`` (default :data:`DRIVING`).

    A robot :class:`~abnet.tasks.Task` trains on rows of (state, observation vector, label);
    this task on windows of camera frames ``(B, T, 3, H, W)``, read by the CNN + LSTM
    backbone of :class:`abnet.models.DrivingModel` (Appendix B.3), and its HOCBF changes with
    every run's road and parked car (:func:`abnet.models.batch_hocbf`, built per batch by the
    model). The NMPC expert (:class:`abnet.experts.NMPCExpert`) labels the episodes that
    ``generate`` writes. The plans and the paper's Tables 3 and 4 are
    :data:`abnet.tasks.BENCHMARKS` ``["driving"]``.

    Attributes:
        name: ``"driving"``.
        make_env: ``DrivingConfig | None -> DrivingEnv``, the batched simulator of the
            closed-loop tests (roads, parked cars, camera).
        generate: ``(folder, episodes=, steps=, seed=, workers=, progress=) -> report``
            (``report.generated``: the episodes written now) writes expert episodes into a
            folder (default :func:`abnet.data.generate_driving_dataset`, resumable).
        dataset: ``(folder, cache_bytes=) -> DrivingDataset``, the episodes of a folder.
        models: ``{kind: (label, members, trained, uses the QP)}`` of the models.
        build_model: ``(kind, members, **DrivingModelConfig fields) -> DrivingModel``.
        outcomes: ``(states (T+1, N, 5), barriers (T+1, N), obstacle, margin=) -> outcome``
            with each run's ``min_barrier`` and ``passed`` (default
            :func:`abnet.envs.driving.driving_metrics`).
    """

    name: str = "driving"
    make_env: Callable[..., DrivingEnv] = DrivingEnv
    generate: Callable[..., Any] = generate_driving_dataset
    dataset: Callable[..., DrivingDataset] = DrivingDataset
    models: dict[str, tuple[str, int, bool, bool]] = field(
        default_factory=lambda: DRIVING_MODELS)
    build_model: Callable[..., Any] = build_driving_model
    outcomes: Callable[..., Any] = driving_metrics


DRIVING = DrivingTask()
