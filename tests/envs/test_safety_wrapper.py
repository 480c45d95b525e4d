"""SafetyFilterWrapper on the library's envs, on a user's own Gymnasium env, and in vector envs."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import abnet.envs  # noqa: F401  (registers abnet/Robot2D-v0)
from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, SafetyFilter
from abnet.envs import SafetyFilterWrapper

KEYS = ["barrier", "certified", "fallback", "feasible", "intervened", "margin", "psi", "relaxed",
        "u", "u_nom"]


def _robot(**kwargs) -> SafetyFilterWrapper:
    env = gym.make("abnet/Robot2D-v0", **kwargs)
    return SafetyFilterWrapper(env, SafetyFilter.from_env(env.unwrapped.env))


def _drive(env: gym.Env, action: np.ndarray, episodes: int) -> tuple[int, float, list[dict]]:
    """Episodes of a constant action: (collisions, smallest barrier over sub-steps, infos)."""
    crashes, low, infos = 0, np.inf, []
    for ep in range(episodes):
        env.reset(seed=ep)
        while True:
            _, _, terminated, truncated, info = env.step(action)
            infos.append(info)
            low = min(low, float(info["min_barrier"].min()))
            if terminated or truncated:
                crashes += int(info["collision"])
                break
    return crashes, low, infos


@pytest.mark.filterwarnings("ignore::UserWarning")  # the checker's advice on unbounded boxes
def test_passes_gymnasiums_env_checker():
    env = _robot()
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    sf = info["safety_filter"]
    assert sorted(sf) == KEYS
    assert sf["u"].shape == (2,) and sf["barrier"].shape == (1,) and sf["margin"].shape == (1,)
    assert all(isinstance(sf[k], bool) for k in ("intervened", "feasible", "relaxed", "fallback"))


def test_straight_at_the_obstacle_crashes_unfiltered_and_stops_filtered():
    ahead = np.array([0.0, 1.0])  # no turn, full acceleration, the obstacle ahead
    raw_crashes, raw_low, _ = _drive(gym.make("abnet/Robot2D-v0"), ahead, 3)
    crashes, low, infos = _drive(_robot(), ahead, 3)
    assert raw_crashes == 3 and raw_low < 0
    assert crashes == 0 and low >= 0
    sf = [i["safety_filter"] for i in infos]
    assert any(s["intervened"] for s in sf) and all(s["feasible"] for s in sf)
    # what the env applied is what the filter returned, not what the agent asked for
    braking = next(s for s in sf if s["intervened"])
    assert not np.allclose(braking["u"], braking["u_nom"])


def test_the_applied_action_is_the_filtered_control():
    env = _robot()
    env.reset(seed=3)
    applied = []
    inner = env.env
    step = inner.step
    inner.step = lambda a: (applied.append(np.array(a)), step(a))[1]
    _, _, _, _, info = env.step(np.array([0.2, -0.4]))
    np.testing.assert_array_equal(applied[0], info["safety_filter"]["u"])


class Wall(gym.Env):
    """A user's own env: a cart x = (p, v) under acceleration u, a wall at p = 1."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.dt = 0.05

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([0.0, 0.0])
        return self.x.astype(np.float32), {}

    def step(self, action):
        a = float(np.clip(action, -1.0, 1.0)[0])
        for _ in range(10):  # sub-steps of the zero-order hold
            self.x = self.x + self.dt / 10 * np.array([self.x[1], a])
        hit = self.x[0] > 1.0
        return self.x.astype(np.float32), 0.0, bool(hit), False, {"hit": bool(hit)}


def _wall_filter() -> SafetyFilter:
    def f(x):
        return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)

    def g(x):
        return torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(*x.shape[:-1], 2, 1)

    system = ControlAffineSystem(f, g, state_dim=2, control_dim=1)
    wall = SafetyConstraint(lambda x: 1.0 - x[..., 0], name="wall")
    return SafetyFilter(HOCBF(system, wall, u_min=-1.0, u_max=1.0), penalties=2.0)


def test_a_users_own_env_reads_the_state_from_the_observation():
    env = SafetyFilterWrapper(Wall(), _wall_filter())
    env.reset(seed=0)
    hit = False
    for _ in range(200):
        _, _, terminated, _, info = env.step(np.array([1.0], dtype=np.float32))
        hit |= info["hit"]
    assert not hit and 0.9 < env.unwrapped.x[0] <= 1.0  # close to the wall, never through it
    raw = Wall()
    raw.reset(seed=0)
    assert any(raw.step(np.array([1.0]))[4]["hit"] for _ in range(200))


def test_action_maps_convert_between_agent_and_filter():
    # an agent acting on a scaled action (acceleration / 2); the filter sees the physical one
    seen = []
    env = SafetyFilterWrapper(
        Wall(), _wall_filter(),
        obs_to_state=lambda obs, info: (seen.append(obs.copy()), obs)[1],
        action_to_control=lambda a: 2.0 * np.asarray(a),
        control_to_action=lambda u, action: (u / 2.0).astype(np.float32),
    )
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.25], dtype=np.float32))
    assert info["safety_filter"]["u_nom"].tolist() == [0.5]
    assert info["safety_filter"]["u"].tolist() == [0.5]  # safe here: unchanged
    assert len(seen) == 1
    assert env.unwrapped.x[1] == pytest.approx(0.25 * 0.05)  # the env got the action of u


def test_works_in_a_sync_vector_env_and_copies():
    filt = SafetyFilter.from_env(abnet.envs.Robot2D())
    vec = gym.vector.SyncVectorEnv(
        [lambda: SafetyFilterWrapper(gym.make("abnet/Robot2D-v0"), filt) for _ in range(2)])
    vec.reset(seed=0)
    low = np.inf
    for _ in range(150):
        _, _, _, _, info = vec.step(np.tile([0.0, 1.0], (2, 1)))
        low = min(low, float(info["min_barrier"][info["_min_barrier"]].min()))
        assert info["safety_filter"]["u"].shape == (2, 2)
    assert low >= 0
    env = _robot()
    env.reset(seed=0)
    twin = copy.deepcopy(env)
    a = env.step(np.array([0.0, 1.0]))[4]["safety_filter"]["u"]
    b = twin.step(np.array([0.0, 1.0]))[4]["safety_filter"]["u"]
    np.testing.assert_array_equal(a, b)


BAD = [
    ("not a gymnasium env", lambda: SafetyFilterWrapper(object(), _wall_filter()), TypeError,
     r"env must be a gymnasium.Env, received object"),
    ("not a filter", lambda: SafetyFilterWrapper(Wall(), None), TypeError,
     r"filt must be an abnet.cbf.SafetyFilter or a function env -> SafetyFilter, received "
     r"NoneType"),
    ("a factory that returns no filter",
     lambda: SafetyFilterWrapper(Wall(), lambda env: "filter").reset(), TypeError,
     r"filt\(env\) must return an abnet.cbf.SafetyFilter, returned str"),
    ("action space not the filter's controls",
     lambda: SafetyFilterWrapper(gym.make("abnet/Robot2D-v0"), _wall_filter()), ValueError,
     r"the env's action space Box\(.*\) is not a \(1,\) Box of the filter's controls; pass "
     r"control_to_action="),
    ("a map that is not callable", lambda: SafetyFilterWrapper(Wall(), _wall_filter(),
                                                               obs_to_state=3), TypeError,
     r"obs_to_state must be callable or None, received int"),
]


@pytest.mark.parametrize(("case", "call", "error", "message"), BAD, ids=[c[0] for c in BAD])
def test_bad_input(case, call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_bad_input_at_run_time():
    env = SafetyFilterWrapper(Wall(), _wall_filter())
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(1))
    env.reset()
    with pytest.raises(ValueError, match=r"the nominal control must have 1 entries, received "
                                         r"shape \(2,\)"):
        env.step(np.zeros(2))
    wrong = SafetyFilterWrapper(Wall(), _wall_filter(), obs_to_state=lambda o, i: [0.0])
    wrong.reset()
    with pytest.raises(ValueError, match=r"obs_to_state must give 2 numbers, gave shape \(1,\)"):
        wrong.step(np.zeros(1))
    # a NaN action is the filter's fallback (zero), never a NaN sent to the env
    _, _, _, _, info = env.step(np.array([np.nan]))
    assert info["safety_filter"]["fallback"] and info["safety_filter"]["u"].tolist() == [0.0]


def test_driving_builds_the_filter_of_each_episode():
    from abnet.envs import driving_filter

    built = []

    def make(env):
        built.append(float(env.unwrapped.env.scenario.obstacle.s0[0]))
        return driving_filter(env)

    env = SafetyFilterWrapper(gym.make("abnet/Driving-v0"), make)
    env.reset(seed=1)
    env.reset(seed=2)
    assert len(built) == 2 and built[0] != built[1]  # a new parked car, a new filter
    low, sf = np.inf, []
    while True:  # full throttle, no steering
        _, _, terminated, truncated, info = env.step(np.array([3.0, 0.0], dtype=np.float32))
        low = min(low, float(info["min_barrier"].min()))
        sf.append(info["safety_filter"])
        if terminated or truncated:
            break
    assert not info["collision"] and not info["off_road"] and low >= 0
    assert any(s["intervened"] for s in sf) and all(s["feasible"] for s in sf)
    with pytest.raises(TypeError, match=r"env must be an abnet/Driving-v0 env after reset\(\)"):
        driving_filter(Wall())
