"""A first-order low-pass on the model input over the steps of a closed-loop run."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from torch import Tensor


@dataclass(frozen=True)
class InputFilter:
    """Exponential smoothing of the (noisy, normalised) model input, step by step.

    ``z̄_0 = z_0`` and ``z̄_t = alpha ẑ_t + (1 - alpha) z_t``: a fixed low-pass ahead of the
    heads that averages the input noise drawn anew at every step (its variance falls to
    ``(1 - alpha) / (1 + alpha)`` of one draw's for white noise). With ``predict=False``,
    ``ẑ_t = z̄_{t-1}``, which lags ``alpha / (1 - alpha)`` steps behind a moving state; with
    ``predict=True``, ``ẑ_t`` is ``z̄_{t-1}``'s state moved one step by the task's dynamics
    under the control applied (a complementary filter: no lag where the model is exact; the
    observation must begin with the state, as the robot tasks' do). The QP's constraints
    keep reading the true state, so the safety guarantee does not depend on the filter.

    Attributes:
        alpha: weight of the previous (predicted) filtered input, in ``[0, 1)`` (0: no
            filtering).
        predict: move the previous estimate by the dynamics before blending.
    """

    alpha: float = 0.8
    predict: bool = False

    def __post_init__(self) -> None:
        a = self.alpha
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not (
                math.isfinite(a) and 0.0 <= a < 1.0):
            raise ValueError(f"alpha must be a number in [0, 1), got {a!r}")
        if not isinstance(self.predict, bool):
            raise TypeError(f"predict must be a bool, got {type(self.predict).__name__}")

    def step(self, previous: Tensor | None, z: Tensor) -> Tensor:
        """The filtered input of this step.

        Args:
            previous: the filtered input of the previous step (with ``predict``: moved to
                this step), ``(copies, N, d)``, or ``None`` at a run's first step.
            z: this step's input, ``(copies, N, d)``.

        Returns:
            ``(copies, N, d)``, pass it as ``previous`` at the next step.
        """
        if previous is None or self.alpha == 0.0:
            return z
        if previous.shape != z.shape:
            raise ValueError(f"previous must have the shape of z {tuple(z.shape)}, got "
                             f"{tuple(previous.shape)}")
        return self.alpha * previous + (1.0 - self.alpha) * z

    def describe(self) -> dict[str, Any]:
        """JSON-ready settings."""
        return {"input_filter": "predictive" if self.predict else "lowpass",
                "alpha": float(self.alpha)}
