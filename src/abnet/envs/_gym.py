"""Gymnasium wrappers of the batched simulators (one run per Gymnasium env)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ._base import BatchedEnv
from .driving import DrivingConfig, DrivingEnv, obstacle_barrier
from .manipulator import Manipulator
from .robot2d import Robot2D

__all__ = ["DrivingGymEnv", "GymEnv", "ManipulatorGymEnv", "Robot2DGymEnv"]

# RK4 sub-steps per step: dt / 1000 = 1e-4 s, far finer than the dynamics need (the defaults
# are 1 and, for driving, 5); a step costs `substeps` RK4 steps, so 1e9 would hang it.
MAX_SUBSTEPS = 1000
# Steps per episode: 1e6 steps of 0.1 s are 28 hours, the tasks take seconds to a minute.
MAX_EPISODE_STEPS = 1_000_000
# A goal of reset(options={"goal": ...}) lies within the env's goal range widened on each side
# by GOAL_SLACK times its width (widths below 1 count as 1): far enough for any task near the
# trained one, near enough that a typo (1e300, whose distance overflows) is refused.
GOAL_SLACK = 10.0


def _count(value: object, name: str, most: int) -> int:
    """A positive int (numpy integers too, not bools) of at most ``most``, else ValueError."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive int, received {value!r}")
    if value > most:
        raise ValueError(f"{name} must be at most {most}, received {value!r}")
    return int(value)


def _real_array(value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float64 array, or a TypeError unless it holds real numbers (int or float).

    numpy would cast complex numbers to their real part, bools to 0 and 1 and ``None`` to NaN,
    silently: refuse them, and anything that is not a rectangular array.
    """
    if isinstance(value, torch.Tensor):  # a policy's output; bfloat16 has no numpy dtype
        value = value.detach().cpu()
        value = (value.double() if value.is_floating_point() else value).numpy()
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):  # ragged nesting
        arr = None
    if arr is None or arr.dtype.kind not in "iuf":
        got = (f"dtype {arr.dtype}" if arr is not None
               else f"a {type(value).__name__} that is no rectangular array")
        raise TypeError(f"{name} must be real numbers (int or float) of shape {shape}, received "
                        f"{got}")
    return arr.astype(np.float64)


def _clipped_action(space: gym.spaces.Box, action: Any) -> tuple[np.ndarray, bool]:
    """An action as a float64 array of ``space``'s shape, clipped to its bounds.

    Returns:
        ``(a, finite)``: the clipped action and whether the given one was finite (a NaN stays
        NaN after clipping; the callers treat a non-finite action as a diverged step).
    """
    a = _real_array(action, "action", space.shape)
    if a.shape != space.shape:
        raise ValueError(f"action must have shape {space.shape}, received {a.shape}")
    return np.clip(a, space.low, space.high), bool(np.isfinite(a).all())


def _render_mode(mode: object, modes: Sequence[str]) -> str | None:
    """``mode`` if it is None or one of ``modes`` (the env's metadata), else a ValueError."""
    if mode is None or (isinstance(mode, str) and mode in modes):
        return mode
    choices = " or ".join(["None", *map(repr, modes)])
    raise ValueError(f"render_mode must be {choices} (metadata['render_modes'] = {list(modes)}),"
                     f" received {mode!r}")


def _options(options: object, known: tuple[str, ...], owner: str) -> Mapping[str, Any]:
    """The options of ``reset``: a dict (or None) of the keys ``known``, else an error."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise TypeError(f"options must be a dict or None, received {type(options).__name__}")
    unknown = [key for key in options if key not in known]
    if unknown:
        takes = ", ".join(map(repr, known)) or "none"
        raise ValueError(f"unknown options {unknown} ({owner}.reset takes {takes})")
    return options


def _rounded(values: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in values]


def _ended() -> RuntimeError:
    return RuntimeError("the episode has ended; call reset()")


class GymEnv(gym.Env):
    """A :class:`gymnasium.Env` around one run of a :class:`~abnet.envs.BatchedEnv`.

    ``reset`` draws a goal from the env's goal range (or takes ``options={"goal": ...}``) and
    a start state; observations are the model inputs of :meth:`BatchedEnv.observation` as
    float64 arrays. Actions are clipped to the env's control box. The reward is the decrease
    of the goal distance during the step. An episode terminates when a safety constraint is
    violated at a sub-step (``min_barrier < 0``) or the goal is within ``goal_tolerance``, and
    is truncated after ``max_episode_steps``. ``info`` holds ``"barrier"`` (J,) at the new
    state, ``"min_barrier"`` (J,) over the sub-steps, ``"state"`` (n,), ``"goal"`` and
    ``"goal_distance"``; after a step also ``"collision"``, ``"goal_reached"`` and
    ``"diverged"``.

    An action is an array of real numbers (int or float; a numpy array, a list or a torch
    tensor) of exactly the action space's shape: complex numbers, bools, ``None`` entries and
    other shapes are refused (``TypeError`` / ``ValueError``), never cast. A non-finite action
    (NaN or +-inf, checked before clipping), or a step whose state or barrier values become
    non-finite, *diverges*: the episode terminates with ``info["diverged"] = True``, the state
    stays at its last finite value (the returned observation and ``info`` describe it) and the
    reward is 0. Such a step is never reported as safe progress.

    ``reset(options=...)`` takes ``None`` or a dict whose only key is ``"goal"``: ``None`` (a
    drawn goal) or ``goal_dim`` finite real numbers (a plain number where ``goal_dim`` is 1)
    within the env's :attr:`~abnet.envs.BatchedEnv.goal_range` widened on each side by
    10 times its width (``GOAL_SLACK``), a width below 1 counting as 1 (Robot2D's default
    dst range [-10, 10] admits dst in [-210, 210]); farther goals are a mistake, not a task.
    Once an episode has terminated or been truncated, ``step`` raises ``RuntimeError`` until
    ``reset``. The env pickles and deep-copies, and a copy continues exactly as the original.
    It draws no frames: ``render_mode`` is ``None`` (``metadata["render_modes"]`` is empty).

    Args:
        env: the batched simulator (its dtype is used for the internal state).
        max_episode_steps: truncation horizon, 1 to 10**6 (``MAX_EPISODE_STEPS``).
        substeps: RK4 sub-steps per ``dt`` (see :meth:`BatchedEnv.step`), 1 to 1000
            (``MAX_SUBSTEPS``).
        goal_tolerance: distance at which the goal counts as reached (positive, finite).
        random_start: draw start states with the reset generator (environments whose
            :meth:`~BatchedEnv.initial_state` supports it); otherwise the standard start.
        render_mode: ``None``, the only mode (Gymnasium's ``make`` passes it).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        env: BatchedEnv,
        *,
        max_episode_steps: int = 200,
        substeps: int = 1,
        goal_tolerance: float = 0.5,
        random_start: bool = False,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(env, BatchedEnv):
            raise TypeError(f"env must be a BatchedEnv, received {type(env).__name__}")
        max_episode_steps = _count(max_episode_steps, "max_episode_steps", MAX_EPISODE_STEPS)
        substeps = _count(substeps, "substeps", MAX_SUBSTEPS)
        if (
            isinstance(goal_tolerance, (bool, np.bool_))
            or not isinstance(goal_tolerance, numbers.Real)
            or not (math.isfinite(goal_tolerance) and goal_tolerance > 0)
        ):
            raise ValueError(
                f"goal_tolerance must be a positive finite number, received {goal_tolerance!r}"
            )
        self.render_mode = _render_mode(render_mode, self.metadata["render_modes"])
        self.env = env
        self.max_episode_steps = max_episode_steps
        self.substeps = substeps
        self.goal_tolerance = float(goal_tolerance)
        self.random_start = bool(random_start)
        lo, hi = (b.cpu().numpy().astype(np.float64) for b in env.control_bounds)
        self.action_space = gym.spaces.Box(low=lo, high=hi, dtype=np.float64)
        self.observation_space = gym.spaces.Box(
            low=-np.inf, high=np.inf, shape=(env.obs_dim,), dtype=np.float64
        )
        self._x: torch.Tensor | None = None
        self._goal: torch.Tensor | None = None
        self._t = 0
        self._ended = False

    def _torch_generator(self) -> torch.Generator:
        seed = int(self.np_random.integers(0, 2**63 - 1))
        return torch.Generator().manual_seed(seed)

    def _obs(self) -> np.ndarray:
        z = self.env.observation(self._x, self._goal)[0]
        return z.detach().cpu().numpy().astype(np.float64, copy=True)

    def _info(self, barrier: torch.Tensor, low: torch.Tensor) -> dict[str, Any]:
        return {
            "barrier": barrier[0].cpu().numpy().copy(),
            "min_barrier": low[0].cpu().numpy().copy(),
            "state": self._x[0].cpu().numpy().copy(),
            "goal": self._goal[0].cpu().numpy().copy(),
            "goal_distance": float(self.env.goal_distance(self._x, self._goal)[0]),
        }

    def _check_goal(self, goal: Any) -> torch.Tensor:
        """``options["goal"]`` as a (1, goal_dim) tensor, or the error that says what is wrong."""
        env = self.env
        dim = env.goal_dim
        g = _real_array(goal, "options['goal']", (dim,))
        if g.shape != (dim,) and not (dim == 1 and g.shape == ()):
            raise ValueError(f"options['goal'] must have shape ({dim},) (goal_dim), received "
                             f"{g.shape}")
        g = g.reshape(dim)
        if not np.isfinite(g).all():
            raise ValueError(f"options['goal'] must be finite, received {g.tolist()}")
        lo, hi = (np.asarray(b, dtype=np.float64) for b in env.goal_range)
        margin = GOAL_SLACK * np.maximum(hi - lo, 1.0)
        low, high = lo - margin, hi + margin
        if ((g < low) | (g > high)).any():
            raise ValueError(
                f"options['goal'] must lie in {_rounded(low)} .. {_rounded(high)} (the goal "
                f"range {_rounded(lo)} .. {_rounded(hi)} widened on each side by "
                f"{GOAL_SLACK:g} times its width), received {g.tolist()}"
            )
        return torch.as_tensor(g, dtype=env.dtype, device=env.device).reshape(1, dim)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options`` may hold ``"goal"`` (goal_dim,) to fix the goal."""
        goal = _options(options, ("goal",), type(self).__name__).get("goal")
        goal = None if goal is None else self._check_goal(goal)
        super().reset(seed=seed)
        gen = self._torch_generator()
        env = self.env
        self._goal = env.sample_goals(1, generator=gen) if goal is None else goal
        x = env.initial_state(1, generator=gen if self.random_start else None)
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"the start state of {type(env).__name__} must be finite, got "
                             f"{x[0].tolist()}")
        self._x = x
        self._t = 0
        self._ended = False
        b = env.barrier(self._x)
        return self._obs(), self._info(b, b)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one (clipped) action for ``dt``; returns the Gymnasium 5-tuple."""
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise _ended()
        a, finite_action = _clipped_action(self.action_space, action)
        self._t += 1
        if finite_action:
            u = torch.as_tensor(a, dtype=self.env.dtype, device=self.env.device).unsqueeze(0)
            before = float(self.env.goal_distance(self._x, self._goal)[0])
            x, info = self.env.step(self._x, u, substeps=self.substeps)
            diverged = bool(info.diverged.any())
        else:
            diverged = True
        if diverged:  # keep the last finite state; the episode ends here
            b = self.env.barrier(self._x)
            out = self._info(b, b)
            out.update(collision=False, goal_reached=False, diverged=True)
            self._ended = True
            return self._obs(), 0.0, True, False, out
        self._x = x
        out = self._info(info.barrier, info.min_barrier)
        unsafe = bool((info.min_barrier < 0).any())
        reached = out["goal_distance"] <= self.goal_tolerance
        out["collision"] = unsafe
        out["goal_reached"] = reached
        out["diverged"] = False
        reward = before - out["goal_distance"]
        truncated = self._t >= self.max_episode_steps and not (unsafe or reached)
        self._ended = unsafe or reached or truncated
        return self._obs(), float(reward), unsafe or reached, truncated, out

    def render(self) -> None:
        """Nothing: these envs draw no frames (``render_mode`` is ``None``)."""
        return None


class Robot2DGymEnv(GymEnv):
    """:class:`GymEnv` of :class:`~abnet.envs.Robot2D`; keyword arguments go to Robot2D.

    Example:
        >>> env = Robot2DGymEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, info["barrier"].shape
        ((5,), (1,))
    """

    def __init__(
        self,
        *,
        max_episode_steps: int = 200,
        substeps: int = 1,
        goal_tolerance: float = 0.5,
        render_mode: str | None = None,
        **robot_kwargs: Any,
    ) -> None:
        super().__init__(
            Robot2D(**robot_kwargs),
            max_episode_steps=max_episode_steps,
            substeps=substeps,
            goal_tolerance=goal_tolerance,
            render_mode=render_mode,
        )


class ManipulatorGymEnv(GymEnv):
    """:class:`GymEnv` of :class:`~abnet.envs.Manipulator` with random start states.

    Keyword arguments other than the :class:`GymEnv` ones go to Manipulator.
    """

    def __init__(
        self,
        *,
        max_episode_steps: int = 400,
        substeps: int = 1,
        goal_tolerance: float = 0.2,
        random_start: bool = True,
        render_mode: str | None = None,
        **manipulator_kwargs: Any,
    ) -> None:
        super().__init__(
            Manipulator(**manipulator_kwargs),
            max_episode_steps=max_episode_steps,
            substeps=substeps,
            goal_tolerance=goal_tolerance,
            random_start=random_start,
            render_mode=render_mode,
        )


class DrivingGymEnv(gym.Env):
    """A :class:`gymnasium.Env` of one run of the driving simulator, seen through its camera.

    Each ``reset`` draws a scenario (a random lane, a parked car 20-40 m ahead, lighting and
    colours) and a start state from the reset generator, through
    :meth:`~abnet.envs.DrivingEnv.reset`. The observation is the front-camera image as an
    8-bit RGB array (H, W, 3) (``uint8``, ``round(255 x)`` of the rendered frame, as the
    driving datasets serve it: ``obs.transpose(2, 0, 1) / 255`` is a frame the driving
    models read). The action is the car's control (acceleration [m/s²], steering rate
    [rad/s]), clipped to the vehicle's bounds and held for ``dt``.

    As in :class:`GymEnv`, the reward is the decrease of the goal distance during the step;
    the goal is the pass line ``pass_margin`` metres beyond the parked car along the lane,
    so the reward is the car's progress along the lane. An episode terminates when the car
    hits the parked car (the obstacle barrier < 0 at a sub-step), leaves the road (its centre
    beyond a road edge) or crosses the pass line, and is truncated after
    ``max_episode_steps``. A non-finite action, or a step whose state or barrier becomes
    non-finite, *diverges* as in :class:`GymEnv` (terminated, reward 0, the last finite state
    kept); actions are checked as there (real numbers of shape (2,)), ``step`` after the end
    of an episode raises until ``reset``, and the env pickles. ``reset`` takes no options
    (``None`` or an empty dict). ``info`` holds ``"barrier"`` (1,) at the new state,
    ``"min_barrier"`` (1,) over the sub-steps, ``"state"`` (5,) = (s, d, μ, v, δ),
    ``"goal_distance"`` (negative beyond the pass line) and ``"edge_distance"`` (of the car's
    centre from the nearer road edge); after a step also ``"collision"``, ``"off_road"``,
    ``"goal_reached"`` and ``"diverged"``.

    Args:
        config: the scenario distribution, integration and camera (default
            :class:`~abnet.envs.DrivingConfig`).
        max_episode_steps: truncation horizon (default ``config.steps``, 100 steps of 0.1 s),
            at most 10**6; ``config.substeps`` must be at most 1000 (as in :class:`GymEnv`).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns the observation).

    Example:
        >>> env = DrivingGymEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype, env.action_space.shape
        ((45, 155, 3), dtype('uint8'), (2,))
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        config: DrivingConfig | None = None,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if config is not None and not isinstance(config, DrivingConfig):
            raise TypeError(f"config must be a DrivingConfig, received {type(config).__name__}")
        self.env = DrivingEnv(config)
        cfg = self.env.config
        if max_episode_steps is None:
            max_episode_steps = cfg.steps
        max_episode_steps = _count(max_episode_steps, "max_episode_steps", MAX_EPISODE_STEPS)
        _count(cfg.substeps, "config.substeps", MAX_SUBSTEPS)
        self.render_mode = _render_mode(render_mode, self.metadata["render_modes"])
        self.max_episode_steps = max_episode_steps
        self.metadata = {**self.metadata, "render_fps": 1.0 / cfg.dt}
        lo = np.asarray(cfg.vehicle.u_min, dtype=np.float32)
        hi = np.asarray(cfg.vehicle.u_max, dtype=np.float32)
        self.action_space = gym.spaces.Box(low=lo, high=hi, dtype=np.float32)
        shape = (cfg.camera.height, cfg.camera.width, 3)
        self.observation_space = gym.spaces.Box(low=0, high=255, shape=shape, dtype=np.uint8)
        self._x: torch.Tensor | None = None
        self._frame: np.ndarray | None = None
        self._t = 0
        self._ended = False

    def _observe(self) -> np.ndarray:
        frame = self.env.render(self._x)[0]  # (3, H, W) in [0, 1]
        levels = frame.mul(255).round_().clamp_(0, 255).to(torch.uint8)
        self._frame = levels.permute(1, 2, 0).contiguous().cpu().numpy()
        return self._frame.copy()

    def _barrier(self) -> torch.Tensor:
        return obstacle_barrier(self._x, self.env.scenario.obstacle)[:, None]  # (1, 1)

    def _goal_distance(self) -> float:
        pass_line = float(self.env.scenario.obstacle.s0[0]) + self.env.config.pass_margin
        return pass_line - float(self._x[0, 0])

    def _info(self, barrier: torch.Tensor, low: torch.Tensor) -> dict[str, Any]:
        x = self._x[0]
        return {
            "barrier": barrier[0].cpu().numpy().astype(np.float64),
            "min_barrier": low[0].cpu().numpy().astype(np.float64),
            "state": x.cpu().numpy().astype(np.float64),
            "goal_distance": self._goal_distance(),
            "edge_distance": 0.5 * float(self.env.scenario.road.width[0]) - abs(float(x[1])),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw a scenario and a start state; returns the first image and ``info``."""
        _options(options, (), type(self).__name__)
        super().reset(seed=seed)
        scenario_seed = int(self.np_random.integers(0, 2**63 - 1))
        self._x, _ = self.env.reset(1, seed=scenario_seed)
        self._t = 0
        self._ended = False
        b = self._barrier()
        return self._observe(), self._info(b, b)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one (clipped) control for ``dt``; returns the Gymnasium 5-tuple."""
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise _ended()
        a, finite_action = _clipped_action(self.action_space, action)
        self._t += 1
        before = self._goal_distance()
        diverged = not finite_action
        if finite_action:
            u = torch.as_tensor(a, dtype=self.env.dtype).unsqueeze(0)
            x, info = self.env.step(self._x, u)
            diverged = bool(info.diverged.any()) or not bool(torch.isfinite(x).all())
        if diverged:  # keep the last finite state; the episode ends here
            b = self._barrier()
            out = self._info(b, b)
            out.update(collision=False, off_road=False, goal_reached=False, diverged=True)
            self._ended = True
            return self._observe(), 0.0, True, False, out
        self._x = x
        out = self._info(info.barrier, info.min_barrier)
        collision = bool((info.min_barrier < 0).any())
        off_road = out["edge_distance"] < 0
        reached = out["goal_distance"] <= 0
        out.update(collision=collision, off_road=off_road, goal_reached=reached, diverged=False)
        terminated = collision or off_road or reached
        truncated = self._t >= self.max_episode_steps and not terminated
        self._ended = terminated or truncated
        reward = before - out["goal_distance"]
        return self._observe(), float(reward), terminated, truncated, out

    def render(self) -> np.ndarray | None:
        """The current camera image (H, W, 3) ``uint8`` with ``render_mode="rgb_array"``."""
        if self.render_mode is None or self._frame is None:
            return None
        return self._frame.copy()
