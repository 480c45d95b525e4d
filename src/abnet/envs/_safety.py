"""A Gymnasium wrapper that passes every action through a :class:`~abnet.cbf.SafetyFilter`."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ..cbf import SafetyFilter

__all__ = ["SafetyFilterWrapper", "driving_filter"]


def _vector(value: Any, name: str, dim: int) -> np.ndarray:
    """A float64 (dim,) vector, or a ValueError naming the function that produced it."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must give {dim} real numbers, gave {type(value).__name__}"
                        ) from err
    if arr.shape != (dim,):
        raise ValueError(f"{name} must give {dim} numbers, gave shape {np.shape(value)}")
    return arr


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action of a Gymnasium env through a safety filter before ``env.step``.

    At each step the wrapper reads the state ``x`` of the system the filter models, turns the
    agent's action into a nominal control ``u_nom``, applies ``u, _ = filt(x, u_nom)`` and
    steps the env with the action of ``u``. The agent keeps the env's action and observation
    spaces; what the filter did is ``info["safety_filter"]``:

    * ``"intervened"``, ``"feasible"``, ``"relaxed"``, ``"fallback"``, ``"certified"``: bools
      (see :class:`~abnet.cbf.FilterInfo`; ``certified``: the certificate held at ``x``);
    * ``"u_nom"``, ``"u"``: ``(q,)`` float64, the nominal and applied controls;
    * ``"barrier"``, ``"psi"``, ``"margin"``: ``(J,)`` float64, ``b_j(x)``, ``ψ_{m_j-1}(x)``
      and the top-order margin of ``u`` at the state the filter saw (before the step).

    Args:
        env: the Gymnasium env.
        filt: the :class:`~abnet.cbf.SafetyFilter` of the env's dynamics (e.g.
            ``SafetyFilter.from_env(env.unwrapped.env)`` for the robot and the manipulator),
            or a function ``env -> SafetyFilter`` called after every ``reset`` for envs whose
            constraints change per episode (``abnet/Driving-v0``: the parked car and the
            road; see :func:`abnet.envs.driving_filter`). The wrapper keeps its own
            copy, so one filter can serve many wrapped envs (vector envs).
        obs_to_state: ``(obs, info) -> (n,)``, the filter's state from the last observation
            and info. Default: ``info["state"]`` where the env reports one (the library's
            envs do), else the observation itself.
        action_to_control: ``action -> (q,)`` nominal control; default: the action.
        control_to_action: ``(u (q,), action) -> action``, the env's action of the filtered
            control, given the agent's action too (e.g. to keep its steering where the
            filter acts on the acceleration only); default: ``u`` as an array of the action
            space's dtype and shape.

    Example:
        >>> import gymnasium as gym
        >>> import abnet.envs
        >>> env = gym.make("abnet/Robot2D-v0")
        >>> filt = SafetyFilter.from_env(env.unwrapped.env)
        >>> env = SafetyFilterWrapper(env, filt)
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> report = info["safety_filter"]
        >>> report["feasible"], report["u"].shape
        (True, (2,))
    """

    def __init__(
        self,
        env: gym.Env,
        filt: SafetyFilter | Callable[[gym.Env], SafetyFilter],
        *,
        obs_to_state: Callable[[Any, dict[str, Any]], Any] | None = None,
        action_to_control: Callable[[Any], Any] | None = None,
        control_to_action: Callable[[np.ndarray, Any], Any] | None = None,
    ) -> None:
        if not isinstance(env, gym.Env):
            raise TypeError(f"env must be a gymnasium.Env, received {type(env).__name__}")
        if not isinstance(filt, SafetyFilter) and not callable(filt):
            raise TypeError(f"filt must be an abnet.cbf.SafetyFilter or a function env -> "
                            f"SafetyFilter, received {type(filt).__name__}")
        for name, fn in (("obs_to_state", obs_to_state), ("action_to_control", action_to_control),
                         ("control_to_action", control_to_action)):
            if fn is not None and not callable(fn):
                raise TypeError(f"{name} must be callable or None, received {type(fn).__name__}")
        gym.utils.RecordConstructorArgs.__init__(
            self, filt=filt, obs_to_state=obs_to_state, action_to_control=action_to_control,
            control_to_action=control_to_action)
        gym.Wrapper.__init__(self, env)
        self.control_to_action = control_to_action
        self._make = None if isinstance(filt, SafetyFilter) else filt
        self.filter: SafetyFilter | None = None
        if self._make is None:
            self._use(filt)
        self.obs_to_state = obs_to_state
        self.action_to_control = action_to_control
        self._last: tuple[Any, dict[str, Any]] | None = None

    def _use(self, filt: Any) -> None:
        """Take (a copy of) ``filt`` after checking it against the action space."""
        if not isinstance(filt, SafetyFilter):
            raise TypeError(f"filt(env) must return an abnet.cbf.SafetyFilter, returned "
                            f"{type(filt).__name__}")
        q = filt.hocbf.system.control_dim
        space = self.env.action_space
        if self.control_to_action is None and not (
                isinstance(space, gym.spaces.Box) and space.shape == (q,)):
            raise ValueError(
                f"the env's action space {space} is not a ({q},) Box of the filter's "
                "controls; pass control_to_action= (and action_to_control=)"
            )
        self.filter = copy.copy(filt)  # its own held control ("hold")
        self.filter.reset()

    def _state(self) -> np.ndarray:
        n = self.filter.hocbf.system.state_dim
        obs, info = self._last
        if self.obs_to_state is not None:
            return _vector(self.obs_to_state(obs, info), "obs_to_state", n)
        if isinstance(info, dict) and "state" in info:
            return _vector(info["state"], 'info["state"]', n)
        return _vector(obs, "the observation (pass obs_to_state=)", n)

    def _action(self, u: np.ndarray, action: Any) -> Any:
        if self.control_to_action is not None:
            return self.control_to_action(u, action)
        space = self.env.action_space
        return u.astype(space.dtype).reshape(space.shape)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env and the filter's held control."""
        obs, info = self.env.reset(**kwargs)
        if self._make is not None:  # constraints of this episode (e.g. a new parked car)
            self._use(self._make(self.env))
        self.filter.reset()
        self._last = (obs, info)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Filter ``action``, step the env with the result; ``info["safety_filter"]`` says how."""
        if self._last is None:
            raise RuntimeError("call reset() before step()")
        q = self.filter.hocbf.system.control_dim
        u_nom = (action if self.action_to_control is None else self.action_to_control(action))
        u_nom = np.asarray(u_nom, dtype=np.float64).reshape(-1)
        if u_nom.shape != (q,):
            raise ValueError(f"the nominal control must have {q} entries, received shape "
                             f"{np.shape(u_nom)}")
        x = torch.from_numpy(self._state())
        u, fi = self.filter(x, torch.from_numpy(u_nom))
        u = u.detach().numpy().astype(np.float64)
        obs, reward, terminated, truncated, info = self.env.step(self._action(u, action))
        cert = fi.certificate
        info = dict(info)
        info["safety_filter"] = {
            "intervened": bool(fi.intervened), "feasible": bool(fi.feasible),
            "relaxed": bool(fi.relaxed), "fallback": bool(fi.fallback),
            "certified": bool(cert.holds), "u_nom": u_nom, "u": u,
            "barrier": cert.psi[..., 0].numpy().astype(np.float64),
            "psi": fi.psi.numpy().astype(np.float64),
            "margin": fi.margin.numpy().astype(np.float64),
        }
        self._last = (obs, info)
        return obs, reward, terminated, truncated, info


def driving_filter(env: gym.Env, penalties: Any = 1.0, *, lane_margin: float | None = 1.0,
                   **kwargs: Any) -> SafetyFilter:
    """The safety filter of the current episode of ``abnet/Driving-v0``: its parked car and road.

    For :class:`SafetyFilterWrapper`, which calls it after every reset:
    ``SafetyFilterWrapper(gym.make("abnet/Driving-v0"), driving_filter)``. The HOCBF is
    :func:`abnet.envs.driving.driving_hocbf` of the episode's scenario (the obstacle and,
    with ``lane_margin``, both road edges) with the vehicle's control bounds; the filter's
    state is ``info["state"] = (s, d, μ, v, δ)``.

    Args:
        env: the (wrapped) :class:`~abnet.envs.DrivingGymEnv`, after ``reset``.
        penalties: the constant gains p_1, p_2 (see :class:`~abnet.cbf.SafetyFilter`).
        lane_margin: distance kept from each road edge [m], or ``None`` for the obstacle only.
        **kwargs: passed to :class:`~abnet.cbf.SafetyFilter`.
    """
    from .driving import driving_hocbf

    sim = getattr(env.unwrapped, "env", None)
    scenario = getattr(sim, "scenario", None)
    if scenario is None:
        raise TypeError(f"env must be an abnet/Driving-v0 env after reset(), received "
                        f"{type(env.unwrapped).__name__}")
    hocbf = driving_hocbf(scenario.road, scenario.obstacle, sim.config.vehicle,
                          lane_margin=lane_margin)
    return SafetyFilter(hocbf, penalties, **kwargs)
