"""Observation noise: the input noise of the closed-loop tests and of noise-aware training.

Sec. 4.1: "uniformly distributed noise, 10% of the input magnitude".
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["NOISE_DRAWS", "InputNoise", "NoiseMode", "noise_process"]

# How many noise draws a model gets per step: one for the whole model (a sensor), or one per
# member (head, ensemble member, dropout sample; the paper's protocol).
NOISE_DRAWS = ("shared", "per-member")


class NoiseMode(str, enum.Enum):
    """How the model input is perturbed.

    ``UNIFORM``: ``obs * (1 + level * U(-1, 1))`` on the raw observation, i.e. uniform
    noise of ``level`` times the input magnitude (the paper's text). ``GAUSSIAN``:
    ``z + level * N(0, 1)`` on the normalised input (what the authors' code does).
    """

    UNIFORM = "uniform"
    GAUSSIAN = "gaussian"

    @classmethod
    def resolve(cls, value: NoiseMode | str) -> NoiseMode:
        """Accept a member or its name; the error lists the valid choices."""
        if isinstance(value, cls):
            return value
        try:
            return cls(str(value).lower())
        except ValueError:
            choices = ", ".join(repr(m.value) for m in cls)
            raise ValueError(f"noise mode must be one of {choices}, got {value!r}") from None


def check_level(level: object) -> None:
    """Raise ``ValueError`` unless ``level`` is a finite real number ``>= 0`` (not a bool)."""
    if (
        not isinstance(level, (int, float))
        or isinstance(level, bool)
        or (isinstance(level, float) and not math.isfinite(level))
        or level < 0
    ):
        raise ValueError(f"level must be a non-negative number and finite, got {level!r}")


def check_noise_draws(value: object, name: str = "noise_draws") -> bool:
    """``True`` for ``"shared"``, ``False`` for ``"per-member"``; else ``ValueError``."""
    if not isinstance(value, str) or value not in NOISE_DRAWS:
        raise ValueError(f"{name} must be 'shared' (one draw per step for the whole model) or "
                         f"'per-member' (one draw per member, the paper's protocol), got "
                         f"{value!r}")
    return value == "shared"


def noise_process(shared: bool) -> str:
    """The noise process in words, as the tables state it."""
    return "one draw per step for the whole model" if shared else "one draw per member"


@dataclass(frozen=True)
class InputNoise:
    """Noise applied to the model input at every closed-loop step.

    Attributes:
        level: noise magnitude (0.1 in the paper), a finite number ``>= 0``; 0 disables
            noise.
        mode: a :class:`NoiseMode` (or its name).
        shared: one draw per step for the whole model, shared by all its heads / ensemble
            members / dropout samples (a robot has one sensor; the default); ``False``: every
            member receives its own noisy copy (the paper's protocol).
    """

    level: float = 0.1
    mode: NoiseMode | str = NoiseMode.UNIFORM
    shared: bool = True

    def __post_init__(self) -> None:
        check_level(self.level)
        if not isinstance(self.shared, bool):
            raise TypeError(f"shared must be a bool, got {type(self.shared).__name__}")
        object.__setattr__(self, "mode", NoiseMode.resolve(self.mode))

    def apply(
        self,
        obs: Tensor,
        mean: Tensor,
        std: Tensor,
        copies: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Normalise and perturb a batch of observations for ``copies`` model members.

        Args:
            obs: ``(N, d)`` raw observations of ``N`` runs.
            mean: ``(d,)`` normalisation mean.
            std: ``(d,)`` normalisation std.
            copies: number of model members (heads, ensemble members, dropout samples).
            generator: random generator for the draws.

        Returns:
            ``(copies, N, d)`` normalised noisy inputs (identical along dim 0 when
            ``shared`` or ``level == 0``).
        """
        draws = 1 if self.shared else copies
        shape = (draws, *obs.shape)
        # drawn where the generator is (the global one: the observations' device), then moved
        at = obs.device if generator is None else generator.device
        if self.level == 0:
            z = ((obs - mean) / std).unsqueeze(0)
        elif self.mode is NoiseMode.UNIFORM:
            u = torch.rand(shape, generator=generator, dtype=obs.dtype, device=at).to(obs.device)
            noisy = obs * (1.0 + self.level * (2.0 * u - 1.0))
            z = (noisy - mean) / std
        else:
            eps = torch.randn(shape, generator=generator, dtype=obs.dtype, device=at)
            eps = eps.to(obs.device)
            z = (obs - mean) / std + self.level * eps
        return z.expand(copies, *obs.shape) if z.shape[0] != copies else z

    def describe(self) -> dict[str, object]:
        """JSON-ready description of the settings."""
        return {
            "noise": float(self.level), "noise_mode": self.mode.value,
            "shared_noise": bool(self.shared),
        }
