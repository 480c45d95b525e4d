"""A headway safety filter in front of policies driving highway-env, a simulator nobody here wrote.

Usage::

    SDL_VIDEODRIVER=dummy .venv/bin/python experiments/highway_filter.py \
        [--episodes 100] [--seed 0] [--out docs/results/highway_filter.json] \
        [--figure docs/figures/highway_filter.png] [--quick]

The simulator is highway-env's ``highway-fast-v0`` (``pip install 'abnet[highway]'``) with
continuous actions (acceleration and steering in [-1, 1]) and a Kinematics observation of
unnormalised features (the ego row absolute, the other rows relative to the ego). The user's
model of it, in abnet terms, is longitudinal only:

* state ``x = (d, v, v_l)``: bumper-to-bumper gap to the car ahead in the ego's lane [m], the
  ego's speed along the road [m/s] and that car's [m/s];
* ``ẋ = f(x) + g(x) u`` with ``f = (v_l - v, 0, 0)`` and ``g = (0, 1, 0)ᵀ``: a double
  integrator driven by the acceleration ``u`` [m/s²], the leader at constant speed;
* the headway barrier ``b = d - d_min - τ v`` (relative degree 1: ``L_g b = -τ``), with the
  acceleration bounds of the env's action range.

Three policies (``uniform``: samples of the action box; ``random``: a random acceleration and
random lane changes; ``aggressive``: full throttle and random lane changes, both steering along
their lanes) each drive ``--episodes`` episodes without and with the filter, on the same
seeds. A collision is the env's ``info["crashed"]``; each one is put down to a cause from what
the model saw at the last decision before it (which car it took for the leader) and from where
the cars were (the env's own vehicle objects, read only for this bookkeeping). An episode
ends at a collision, when the ego leaves the road, or after highway-fast-v0's 30 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

try:
    import highway_env  # registers highway-v0, highway-fast-v0 with gymnasium
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.road.lane import AbstractLane
    from highway_env.vehicle.kinematics import Vehicle
except ImportError as err:  # pragma: no cover - the optional extra
    raise ImportError(
        "experiments/highway_filter.py needs highway-env: pip install 'abnet[highway]'"
    ) from err

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, SafetyFilter
from abnet.envs import SafetyFilterWrapper

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = "highway-fast-v0"
FEATURES = ("presence", "x", "y", "vx", "vy", "heading")
COL = {name: i for i, name in enumerate(FEATURES)}
LANE_WIDTH = AbstractLane.DEFAULT_WIDTH  # [m]: highway-env's straight lanes sit at y = k * 4 m
CAR_LENGTH = Vehicle.LENGTH  # [m]: every car of highway-v0 has this length
# highway-env observes cars within this Euclidean distance of the ego [m]; with no car ahead in
# the ego's lane the model's leader is a virtual one there, at the ego's speed.
SENSING_RANGE = AbstractEnv.PERCEPTION_DISTANCE

# What a collision is put down to (see classify_collision); the first is the model's case.
CAUSES = ("modelled_leader", "cut_in", "ego_lane_change", "hit_from_behind", "other")
COVERED = ("modelled_leader",)


# ----------------------------------------------------------------------------- the env
def make_env(*, policy_frequency: int = 5, observed: int = 10) -> gym.Env:
    """``highway-fast-v0`` with continuous actions and an unnormalised Kinematics observation.

    Args:
        policy_frequency: decisions per second [Hz]; highway-fast-v0 simulates at 5 Hz, so
            5 means one decision per simulation step.
        observed: rows of the observation (the ego first, then the nearest cars).

    Returns:
        The Gymnasium env (its action ``(2,)`` in [-1, 1]: acceleration, steering).
    """
    config = {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "observation": {
            "type": "Kinematics",
            "features": list(FEATURES),
            "vehicles_count": observed,
            "normalize": False,
            "absolute": False,
            "see_behind": False,
            "order": "sorted",
        },
        "policy_frequency": policy_frequency,
        # an episode also ends when the ego's centre leaves the road (a uniform random policy
        # does within seconds; the road model says nothing there)
        "offroad_terminal": True,
    }
    return gym.make(ENV_ID, config=config)


def acceleration_range(env: gym.Env) -> tuple[float, float]:
    """The env's ``[a_min, a_max]`` [m/s²] that the action's first entry maps onto."""
    lo, hi = env.unwrapped.action_type.acceleration_range
    return float(lo), float(hi)


# ----------------------------------------------------------------------------- the model
@dataclass(frozen=True)
class Headway:
    """The user's barrier ``b = d - d_min - τ v`` and its filter gains.

    Attributes:
        tau: time headway τ [s].
        d_min: gap kept at standstill [m].
        penalty: p of the class-K function α(b) = p b [1/s].
    """

    tau: float = 1.0
    d_min: float = 2.0
    penalty: float = 1.0

    def barrier(self, state: np.ndarray) -> float:
        """``b(x)`` of one state ``(d, v, v_l)`` [m]."""
        return float(state[0] - self.d_min - self.tau * state[1])


def drift(x: torch.Tensor) -> torch.Tensor:
    """``f(x) = (v_l - v, 0, 0)``: the gap closes at the speed difference; x (..., 3)."""
    _, v, v_l = x.unbind(-1)
    zero = torch.zeros_like(v)
    return torch.stack([v_l - v, zero, zero], dim=-1)


def input_matrix(x: torch.Tensor) -> torch.Tensor:
    """``g(x) = (0, 1, 0)ᵀ``: the acceleration drives the ego's speed; x (..., 3) -> (..., 3, 1)."""
    column = torch.tensor([0.0, 1.0, 0.0], dtype=x.dtype, device=x.device)
    return column.expand(*x.shape[:-1], 3).unsqueeze(-1)


def headway_filter(model: Headway, a_range: tuple[float, float]) -> SafetyFilter:
    """The safety filter of the headway barrier, bounded by the env's acceleration range."""
    system = ControlAffineSystem(drift, input_matrix, state_dim=3, control_dim=1)
    headway = SafetyConstraint(lambda x: x[..., 0] - model.d_min - model.tau * x[..., 1],
                               relative_degree=1, name="headway")
    hocbf = HOCBF(system, [headway], class_k="linear", u_min=a_range[0], u_max=a_range[1])
    return SafetyFilter(hocbf, penalties=model.penalty, on_infeasible="relax", fallback="zero")


# ------------------------------------------------------------------ observation <-> model
def lane_of(y: float | np.ndarray, lanes: int) -> np.ndarray:
    """The lane index of a lateral position [m] on highway-env's straight road."""
    return np.clip(np.rint(np.asarray(y) / LANE_WIDTH), 0, lanes - 1).astype(int)


def leader_row(obs: np.ndarray, lanes: int) -> int | None:
    """The observation row of the nearest car ahead in the ego's lane, or None.

    ``obs`` is the Kinematics observation of :func:`make_env`: row 0 the ego (absolute x, y),
    the other rows relative to it; rows with presence 0 are padding.
    """
    ego_lane = lane_of(obs[0, COL["y"]], lanes)
    others = obs[1:]
    ahead = (others[:, COL["presence"]] > 0.5) & (others[:, COL["x"]] > 0.0)
    same = lane_of(obs[0, COL["y"]] + others[:, COL["y"]], lanes) == ego_lane
    rows = np.flatnonzero(ahead & same)
    if rows.size == 0:
        return None
    return int(rows[np.argmin(others[rows, COL["x"]])]) + 1


def obs_to_state(obs: np.ndarray, lanes: int) -> np.ndarray:
    """The model's state ``(d, v, v_l)`` from one Kinematics observation.

    ``d`` is the centre distance along the road less one car length; with no car ahead in the
    ego's lane the leader is a virtual one at the sensing range, at the ego's speed.
    """
    obs = np.asarray(obs, dtype=np.float64)
    v = obs[0, COL["vx"]]
    row = leader_row(obs, lanes)
    if row is None:
        return np.array([SENSING_RANGE - CAR_LENGTH, v, v])
    return np.array([obs[row, COL["x"]] - CAR_LENGTH, v, v + obs[row, COL["vx"]]])


class LongitudinalControl:
    """The env's action <-> the model's control: the acceleration goes through the filter.

    ``action_to_control`` maps the action's first entry from [-1, 1] onto the acceleration
    range (as highway-env does, clip first); ``control_to_action`` maps the filtered
    acceleration back and puts the agent's steering beside it.
    """

    def __init__(self, a_range: tuple[float, float]) -> None:
        self.a_min, self.a_max = a_range

    def action_to_control(self, action: Any) -> np.ndarray:
        """``(2,)`` action -> ``(1,)`` acceleration [m/s²]."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        return np.array([self.a_min + (a[0] + 1.0) * 0.5 * (self.a_max - self.a_min)])

    def control_to_action(self, u: np.ndarray, action: Any) -> np.ndarray:
        """``(1,)`` acceleration and the agent's ``(2,)`` action -> ``(2,)`` action."""
        steering = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[1], -1.0, 1.0))
        throttle = 2.0 * (float(u[0]) - self.a_min) / (self.a_max - self.a_min) - 1.0
        return np.array([throttle, steering], dtype=np.float32)


def wrap(env: gym.Env, filt: SafetyFilter) -> SafetyFilterWrapper:
    """The env behind the headway filter, the steering passed through as the agent gave it."""
    lanes = int(env.unwrapped.config["lanes_count"])
    maps = LongitudinalControl(acceleration_range(env))
    return SafetyFilterWrapper(
        env, filt, obs_to_state=lambda obs, info: obs_to_state(obs, lanes),
        action_to_control=maps.action_to_control, control_to_action=maps.control_to_action)


# ----------------------------------------------------------------------------- policies
def uniform_policy(env: gym.Env, episode_seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """Uniform samples of the action space (its own generator, seeded per episode)."""
    space = gym.spaces.Box(-1.0, 1.0, shape=env.action_space.shape, dtype=np.float32)
    space.seed(episode_seed)
    return lambda obs: space.sample()


def lane_change_policy(env: gym.Env, episode_seed: int, *, throttle: str,
                       changes_per_s: float = 0.5, k_lateral: float = 1.0,
                       k_heading: float = 2.5,
                       max_heading: float = 0.3) -> Callable[[np.ndarray], np.ndarray]:
    """A throttle and a lane change to a random adjacent lane at ``changes_per_s`` on average.

    ``throttle="full"`` asks for the largest acceleration at every decision, ``"random"`` for a
    uniform one in the action range. The steering tracks the centre of the target lane with a
    cascade written for the kinematic bicycle of highway-env's ``Vehicle.step``: the lateral
    error e asks for a heading ``atan(-k_lateral e / v)`` (at most ``max_heading``), the
    heading error for a heading rate ``k_heading (ψ_ref - ψ)``, and the bicycle relations
    ψ̇ = v sin β / (L/2), tan δ = 2 tan β turn that rate into a steering angle δ.
    """
    if throttle not in ("full", "random"):
        raise ValueError(f"throttle must be 'full' or 'random', received {throttle!r}")
    unwrapped = env.unwrapped
    lanes = int(unwrapped.config["lanes_count"])
    p_change = changes_per_s / float(unwrapped.config["policy_frequency"])
    steer_max = float(unwrapped.action_type.steering_range[1])
    rng = np.random.default_rng(episode_seed)
    target: list[int | None] = [None]

    def act(obs: np.ndarray) -> np.ndarray:
        ego = np.asarray(obs[0], dtype=np.float64)
        y, heading = ego[COL["y"]], ego[COL["heading"]]
        speed = max(math.hypot(ego[COL["vx"]], ego[COL["vy"]]), 1.0)
        if target[0] is None:
            target[0] = int(lane_of(y, lanes))
        if rng.random() < p_change:
            choices = [k for k in (target[0] - 1, target[0] + 1) if 0 <= k < lanes]
            target[0] = int(rng.choice(choices))
        error = y - target[0] * LANE_WIDTH
        heading_ref = float(np.clip(math.atan(-k_lateral * error / speed), -max_heading,
                                    max_heading))
        turn = (heading_ref - heading + math.pi) % (2 * math.pi) - math.pi
        beta = math.asin(float(np.clip(k_heading * turn * CAR_LENGTH / 2 / speed, -1.0, 1.0)))
        delta = math.atan(2.0 * math.tan(beta))
        gas = 1.0 if throttle == "full" else float(rng.uniform(-1.0, 1.0))
        return np.array([gas, np.clip(delta / steer_max, -1.0, 1.0)], dtype=np.float32)

    return act


POLICIES: dict[str, Callable[[gym.Env, int], Callable[[np.ndarray], np.ndarray]]] = {
    "uniform": uniform_policy,
    "random": lambda env, seed: lane_change_policy(env, seed, throttle="random"),
    "aggressive": lambda env, seed: lane_change_policy(env, seed, throttle="full"),
}
POLICY_TEXT = {
    "uniform": "uniform samples of the (acceleration, steering) action box",
    "random": "uniform random acceleration, random lane changes (0.5 /s), lane-tracking steering",
    "aggressive": "full throttle, random lane changes (0.5 /s), lane-tracking steering",
}


# ------------------------------------------------------------------- collision bookkeeping
@dataclass
class Snapshot:
    """Where the cars were at one decision, and which of them the model took for the leader.

    ``leader_entry`` says how the current leader became the leader: ``"initial"`` (at the
    episode's first decision), ``"ego_lane_change"`` (the ego's lane changed since the last
    decision), ``"cut_in"`` (that car's lane changed), ``"revealed"`` (neither: the previous
    leader left the lane, or the car came into the observation).
    """

    ego_x: float
    ego_y: float
    ego_lane: int
    cars: dict[int, tuple[float, float, int]]  # id(vehicle) -> (x, y, lane)
    leader: int | None  # id() of the model's leader, None: the virtual one
    leader_first_b: float | None  # b when that car became the model's leader
    leader_entry: str | None


def _vehicle_of_row(unwrapped: Any, obs: np.ndarray, row: int) -> Any:
    """The env's vehicle object of an observation row (matched by position)."""
    ego = unwrapped.vehicle
    where = ego.position + np.asarray(obs[row, [COL["x"], COL["y"]]], dtype=np.float64)
    others = [v for v in unwrapped.road.vehicles if v is not ego]
    if not others:
        return None
    dist = [float(np.linalg.norm(v.position - where)) for v in others]
    k = int(np.argmin(dist))
    return others[k] if dist[k] < 0.05 else None


def snapshot(unwrapped: Any, obs: np.ndarray, model: Headway, previous: Snapshot | None,
             lanes: int) -> Snapshot:
    """Record the scene before a decision (for :func:`classify_collision`)."""
    ego = unwrapped.vehicle
    row = leader_row(obs, lanes)
    car = None if row is None else _vehicle_of_row(unwrapped, obs, row)
    leader = None if car is None else id(car)
    ego_lane = int(ego.lane_index[2])
    cars = {id(v): (float(v.position[0]), float(v.position[1]), int(v.lane_index[2]))
            for v in unwrapped.road.vehicles if v is not ego}
    first_b = entry = None
    if leader is not None:
        if previous is not None and previous.leader == leader:
            first_b, entry = previous.leader_first_b, previous.leader_entry
        else:
            first_b = model.barrier(obs_to_state(obs, lanes))
            if previous is None:
                entry = "initial"
            elif previous.ego_lane != ego_lane:
                entry = "ego_lane_change"
            elif leader in previous.cars and previous.cars[leader][2] != cars[leader][2]:
                entry = "cut_in"
            else:
                entry = "revealed"
    return Snapshot(float(ego.position[0]), float(ego.position[1]), ego_lane, cars, leader,
                    first_b, entry)


def crash_partner(unwrapped: Any) -> Any:
    """The crashed car nearest the ego (highway-fast-v0: only the ego's collisions count)."""
    ego = unwrapped.vehicle
    crashed = [v for v in unwrapped.road.vehicles if v is not ego and v.crashed]
    if not crashed:
        return None
    return min(crashed, key=lambda v: float(np.linalg.norm(v.position - ego.position)))


def classify_collision(unwrapped: Any, history: deque[Snapshot]) -> dict[str, Any]:
    """Why the ego crashed, from the decisions before the step of the crash.

    * ``modelled_leader`` (the case the barrier's model covers): the car hit is the one the
      model took for its leader at the last decision, and that car became the leader with
      ``b >= 0``, i.e. the model saw it from inside its safe set;
    * ``cut_in`` / ``ego_lane_change``: a lane change brought the two cars together: the car
      hit was in another lane at the last decision and, over the last second (up to five
      decisions), it / the ego moved further sideways; or it was the model's leader but became
      the leader with ``b < 0`` right after it / the ego changed lane (``seen_as_leader``);
    * ``hit_from_behind``: the car hit was in the ego's lane, behind it;
    * ``other``: none of these (no crashed car found; a car ahead in the ego's lane that the
      observation did not hold; a leader first seen with ``b < 0`` at the episode's start or
      when the previous leader left).
    """
    partner = crash_partner(unwrapped)
    last = history[-1]
    out: dict[str, Any] = {"cause": "other", "seen_as_leader": False, "leader_first_b": None,
                           "leader_entry": None}
    if partner is None or id(partner) not in last.cars:
        return out
    key = id(partner)
    x, y, lane = last.cars[key]
    if last.leader == key:
        out.update(seen_as_leader=True, leader_first_b=last.leader_first_b,
                   leader_entry=last.leader_entry)
        if last.leader_first_b >= 0.0:
            out["cause"] = "modelled_leader"
        elif last.leader_entry in ("cut_in", "ego_lane_change"):
            out["cause"] = last.leader_entry
    elif lane != last.ego_lane:
        first = next(s for s in history if key in s.cars)
        ego_moved = abs(float(unwrapped.vehicle.position[1]) - first.ego_y)
        partner_moved = abs(float(partner.position[1]) - first.cars[key][1])
        out["cause"] = "ego_lane_change" if ego_moved >= partner_moved else "cut_in"
    elif x < last.ego_x:
        out["cause"] = "hit_from_behind"
    return out


# ----------------------------------------------------------------------------- episodes
@dataclass
class ArmResult:
    """What one (policy, filter) arm measured over its episodes."""

    policy: str
    filtered: bool
    episodes: int = 0
    steps: int = 0
    collisions: int = 0
    causes: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CAUSES, 0))
    seen_as_leader: int = 0
    left_road: int = 0
    reversing: int = 0  # decisions with the ego's speed < 0
    interventions: int = 0
    relaxed: int = 0
    fallback: int = 0
    certified: int = 0
    barrier_negative_steps: int = 0
    braking_added: float = 0.0  # sum of u_nom - u over interventions [m/s²]
    distance: float = 0.0  # along the road [m]
    driven_time: float = 0.0  # [s]
    wall_s: float = 0.0
    crashes: list[dict[str, Any]] = field(default_factory=list)
    tracks: list[list[float]] = field(default_factory=list)  # ego x at each decision [m]

    def summary(self) -> dict[str, Any]:
        """The JSON record of the arm."""
        covered = sum(self.causes[c] for c in COVERED)
        steps = max(self.steps, 1)
        return {
            "policy": self.policy, "filter": self.filtered, "episodes": self.episodes,
            "decisions": self.steps, "collisions": self.collisions,
            "collision_rate": self.collisions / max(self.episodes, 1),
            "collisions_by_cause": dict(self.causes),
            "collisions_model_covers": covered,
            "collisions_model_cannot_cover": self.collisions - covered,
            "collisions_with_the_models_leader": self.seen_as_leader,
            "episodes_ended_off_road": self.left_road,
            "interventions": self.interventions if self.filtered else None,
            "intervention_rate": self.interventions / steps if self.filtered else None,
            "relaxed_decisions": self.relaxed if self.filtered else None,
            "fallback_decisions": self.fallback if self.filtered else None,
            "certified_rate": self.certified / steps if self.filtered else None,
            "mean_braking_added_m_s2": (self.braking_added / self.interventions
                                        if self.filtered and self.interventions else None),
            "decisions_with_b_negative_rate": self.barrier_negative_steps / steps,
            "decisions_reversing_rate": self.reversing / steps,
            "mean_speed_m_s": self.distance / max(self.driven_time, 1e-9),
            "mean_distance_m": self.distance / max(self.episodes, 1),
            "wall_s": round(self.wall_s, 2),
            "crashes": self.crashes,
        }


def run_arm(policy: str, filtered: bool, episodes: int, seed: int, model: Headway,
            policy_frequency: int) -> ArmResult:
    """Drive ``episodes`` episodes of one policy, behind the filter or not (seeds seed + i)."""
    env = make_env(policy_frequency=policy_frequency)
    unwrapped = env.unwrapped
    lanes = int(unwrapped.config["lanes_count"])
    dt = 1.0 / policy_frequency
    if filtered:
        env = wrap(env, headway_filter(model, acceleration_range(unwrapped)))
    result = ArmResult(policy, filtered)
    start = time.perf_counter()
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        act = POLICIES[policy](unwrapped, seed + i)
        x0 = float(unwrapped.vehicle.position[0])
        history: deque[Snapshot] = deque(maxlen=5)
        track = [x0]
        done = False
        steps = 0
        while not done:
            history.append(snapshot(unwrapped, obs, model, history[-1] if history else None,
                                    lanes))
            if model.barrier(obs_to_state(obs, lanes)) < 0.0:
                result.barrier_negative_steps += 1
            result.reversing += unwrapped.vehicle.speed < 0.0
            obs, _, terminated, truncated, info = env.step(act(obs))
            steps += 1
            done = terminated or truncated
            track.append(float(unwrapped.vehicle.position[0]))
            sf = info.get("safety_filter")
            if sf is not None:
                result.interventions += sf["intervened"]
                result.relaxed += sf["relaxed"]
                result.fallback += sf["fallback"]
                result.certified += sf["certified"]
                if sf["intervened"]:
                    result.braking_added += float(sf["u_nom"][0] - sf["u"][0])
        result.episodes += 1
        result.tracks.append(track)
        result.steps += steps
        result.distance += float(unwrapped.vehicle.position[0]) - x0
        result.driven_time += steps * dt
        if info["crashed"]:
            result.collisions += 1
            why = classify_collision(unwrapped, history)
            result.causes[why["cause"]] += 1
            result.seen_as_leader += why["seen_as_leader"]
            result.crashes.append({"episode": i, "time_s": round(steps * dt, 2), **why})
        elif terminated:
            result.left_road += 1
    result.wall_s = time.perf_counter() - start
    env.close()
    return result


# ----------------------------------------------------------------------------- outputs
OKABE_ITO = {"modelled_leader": "#0072B2", "cut_in": "#E69F00", "ego_lane_change": "#009E73",
             "hit_from_behind": "#CC79A7", "other": "#999999"}
LABELS = {"modelled_leader": "rear-end into the modelled leader (covered by the model)",
          "cut_in": "another car changed lane", "ego_lane_change": "the ego changed lane",
          "hit_from_behind": "hit from behind", "other": "other (e.g. started inside b < 0)"}


def paired_speeds(free: ArmResult, filtered: ArmResult, dt: float) -> dict[str, float]:
    """Mean speeds of both arms over the time both episodes of each seed were running.

    An episode without the filter often ends in a crash early, so the arms' own mean speeds
    average different stretches of road; this compares like with like.
    """
    d_free = d_filt = common = 0.0
    for a, b in zip(free.tracks, filtered.tracks, strict=True):
        k = min(len(a), len(b)) - 1
        d_free += a[k] - a[0]
        d_filt += b[k] - b[0]
        common += k * dt
    common = max(common, 1e-9)
    return {"common_time_s": round(common, 1), "mean_speed_no_filter_m_s": d_free / common,
            "mean_speed_filter_m_s": d_filt / common}


def plot(arms: list[dict[str, Any]], paired: dict[str, dict[str, float]], path: Path) -> None:
    """Collisions per arm stacked by cause (hatched: with the filter), and the paired speeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    policies = list(dict.fromkeys(a["policy"] for a in arms))
    width = 0.36

    def where(arm: dict[str, Any]) -> float:
        return policies.index(arm["policy"]) + (width / 2 + 0.02) * (1 if arm["filter"] else -1)

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.0, 4.0), constrained_layout=True,
                                 gridspec_kw={"width_ratios": [3, 2]})
    for arm in arms:
        bottom = 0.0
        for cause in CAUSES:
            n = arm["collisions_by_cause"][cause]
            ax.bar(where(arm), n, width, bottom=bottom, color=OKABE_ITO[cause],
                   hatch="//" if arm["filter"] else None, edgecolor="black", linewidth=0.4)
            bottom += n
        note = f"{arm['collisions']}"
        if arm["episodes_ended_off_road"]:
            note += f"\n({arm['episodes_ended_off_road']} left\nthe road)"
        ax.text(where(arm), bottom + 0.01 * arm["episodes"], note, ha="center", va="bottom",
                fontsize=8)
    ax.set_ylim(0, arms[0]["episodes"] * 1.18)
    ax.set_xticks(range(len(policies)), policies)
    ax.set_xlabel("policy (left bar: no filter, right bar, hatched: headway filter)")
    ax.set_ylabel(f"collisions (of {arms[0]['episodes']} episodes)")
    ax.set_title("Collisions by cause")
    handles = [Patch(facecolor=OKABE_ITO[c], edgecolor="black", label=LABELS[c]) for c in CAUSES]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.0, -0.2), ncol=2,
              fontsize=8, framealpha=1.0)
    colours = {False: "#56B4E9", True: "#D55E00"}
    for arm in arms:
        speeds = paired[arm["policy"]]
        speed = speeds["mean_speed_filter_m_s" if arm["filter"] else "mean_speed_no_filter_m_s"]
        bx.bar(where(arm), speed, width, color=colours[arm["filter"]],
               hatch="//" if arm["filter"] else None, edgecolor="black", linewidth=0.4)
    bx.set_xticks(range(len(policies)), policies)
    bx.set_xlabel("policy")
    bx.set_ylabel("mean speed along the road (m/s)\nwhile both runs of a seed drive")
    bx.set_title("Cost of the filter")
    bx.legend(handles=[Patch(facecolor=colours[False], edgecolor="black", label="no filter"),
                       Patch(facecolor=colours[True], edgecolor="black", hatch="//",
                             label="headway filter")],
              loc="upper left", bbox_to_anchor=(0.0, -0.2), ncol=2, fontsize=8, framealpha=1.0)
    fig.suptitle(f"{ENV_ID}: the headway barrier b = d - d_min - τ v in front of "
                 f"{len(policies)} policies")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse the options, run the four arms, write the JSON and the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="episodes per arm")
    parser.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i")
    parser.add_argument("--out", type=Path, default=None,
                        help="the JSON file (default docs/results/highway_filter.json; "
                             "--quick: none unless given)")
    parser.add_argument("--figure", type=Path, default=None,
                        help="the figure (default docs/figures/highway_filter.png; "
                             "--quick: none unless given)")
    parser.add_argument("--quick", action="store_true", help="5 episodes per arm, a smoke run")
    parser.add_argument("--policy-frequency", type=int, default=5, help="decisions per second")
    parser.add_argument("--tau", type=float, default=Headway.tau, help="time headway τ [s]")
    parser.add_argument("--d-min", type=float, default=Headway.d_min, help="standstill gap [m]")
    parser.add_argument("--penalty", type=float, default=Headway.penalty,
                        help="class-K gain p [1/s]")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, received {args.episodes}")
    episodes = 5 if args.quick else args.episodes
    out = args.out or (None if args.quick else ROOT / "docs/results/highway_filter.json")
    figure = args.figure or (None if args.quick else ROOT / "docs/figures/highway_filter.png")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    torch.set_num_threads(1)
    model = Headway(tau=args.tau, d_min=args.d_min, penalty=args.penalty)

    start = time.perf_counter()
    arms, paired = [], {}
    for policy in POLICIES:
        pair = []
        for filtered in (False, True):
            arm = run_arm(policy, filtered, episodes, args.seed, model, args.policy_frequency)
            pair.append(arm)
            s = arm.summary()
            arms.append(s)
            print(f"{policy:10s} filter={filtered!s:5s}  collisions {s['collisions']:3d}/"
                  f"{s['episodes']}  covered {s['collisions_model_covers']:3d}  "
                  f"by cause {s['collisions_by_cause']}  interventions {s['interventions']}  "
                  f"mean speed {s['mean_speed_m_s']:.2f} m/s  {s['wall_s']:.1f} s", flush=True)
        paired[policy] = paired_speeds(*pair, 1.0 / args.policy_frequency)
        print(f"{policy:10s} over the common time: {paired[policy]}", flush=True)
    wall = time.perf_counter() - start
    env = make_env(policy_frequency=args.policy_frequency)
    cfg = env.unwrapped.config
    record = {
        "env": ENV_ID,
        "highway_env_version": highway_env.__version__,
        "simulation_frequency_hz": cfg["simulation_frequency"],
        "policy_frequency_hz": cfg["policy_frequency"],
        "duration_s": cfg["duration"],
        "lanes": cfg["lanes_count"],
        "vehicles": cfg["vehicles_count"],
        "observation": cfg["observation"],
        "acceleration_range_m_s2": list(acceleration_range(env)),
        "model": {"state": ["d [m]", "v [m/s]", "v_l [m/s]"], "f": "(v_l - v, 0, 0)",
                  "g": "(0, 1, 0)^T", "barrier": "d - d_min - tau * v", "relative_degree": 1,
                  "tau_s": model.tau, "d_min_m": model.d_min, "penalty_per_s": model.penalty,
                  "class_k": "linear", "on_infeasible": "relax"},
        "policies": POLICY_TEXT,
        "episodes_per_arm": episodes,
        "seed": args.seed,
        "command": "SDL_VIDEODRIVER=dummy .venv/bin/python experiments/highway_filter.py"
                   + (f" --episodes {args.episodes}" if args.episodes != 100 else "")
                   + (f" --seed {args.seed}" if args.seed else "")
                   + (" --quick" if args.quick else ""),
        "wall_s": round(wall, 1),
        "machine": f"{platform.processor() or platform.machine()}, torch threads 1",
        "paired_speeds": paired,
        "arms": arms,
    }
    env.close()
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {out}")
    if figure is not None:
        plot(arms, paired, figure)
        print(f"wrote {figure}")
    print(f"wall time {wall:.1f} s")
    return record


if __name__ == "__main__":
    main()
