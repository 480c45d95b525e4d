"""experiments/highway_filter.py on hand-built highway-env scenes (skips without highway-env)."""

import importlib.util
import os
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "highway_filter.py"


@pytest.fixture(scope="module")
def hf():
    spec = importlib.util.spec_from_file_location("highway_filter", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["highway_filter"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("highway_filter", None)


def on_scene(env, ego, cars):
    """Make env.reset() build this scene: ego = (lane, x [m], v [m/s]), cars: [(lane, x, v)].

    The other cars are plain highway-env Vehicles with no action: constant speed, straight on.
    """
    unwrapped = env.unwrapped

    def create_vehicles():
        road = unwrapped.road
        lane, x, v = ego
        where = road.network.get_lane(("0", "1", lane)).position(x, 0.0)
        car = unwrapped.action_type.vehicle_class(road, where, 0.0, v)
        unwrapped.controlled_vehicles = [car]
        road.vehicles = [car]
        for lane, x, v in cars:
            where = road.network.get_lane(("0", "1", lane)).position(x, 0.0)
            road.vehicles.append(Vehicle(road, where, 0.0, v))

    unwrapped._create_vehicles = create_vehicles


def test_observation_to_state_on_a_constructed_scene(hf):
    env = hf.make_env()
    # the leader 40 m ahead in the ego's lane; a nearer car in the next lane, one beside and
    # behind (in the observation: see_behind=False still keeps cars up to 2 lengths back), one
    # farther ahead in the ego's lane
    on_scene(env, (1, 100.0, 30.0), [(1, 140.0, 20.0), (0, 110.0, 10.0), (1, 92.0, 33.0),
                                     (1, 170.0, 15.0), (2, 120.0, 31.0)])
    obs, _ = env.reset(seed=0)
    assert int(np.sum(obs[:, 0] > 0.5)) == 6  # all five cars observed
    state = hf.obs_to_state(obs, lanes=3)
    np.testing.assert_allclose(state, [40.0 - Vehicle.LENGTH, 30.0, 20.0], atol=1e-4)
    np.testing.assert_allclose(hf.Headway(tau=1.0, d_min=2.0).barrier(state), 35.0 - 2.0 - 30.0,
                               atol=1e-4)
    # no car ahead in the ego's lane: the virtual leader at the sensing range, at the ego's speed
    on_scene(env, (2, 100.0, 25.0), [(1, 140.0, 20.0), (2, 90.0, 20.0)])
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(hf.obs_to_state(obs, lanes=3),
                               [hf.SENSING_RANGE - Vehicle.LENGTH, 25.0, 25.0], atol=1e-4)
    env.close()


def test_action_maps_keep_the_steering(hf):
    maps = hf.LongitudinalControl((-5.0, 5.0))
    np.testing.assert_allclose(maps.action_to_control(np.array([0.5, -0.3])), [2.5])
    np.testing.assert_allclose(maps.control_to_action(np.array([-1.0]), np.array([0.5, -0.3])),
                               [-0.2, -0.3], atol=1e-7)
    # out-of-box actions are clipped first, as highway-env does
    np.testing.assert_allclose(maps.action_to_control(np.array([3.0, 0.1])), [5.0])
    np.testing.assert_allclose(maps.control_to_action(np.array([5.0]), np.array([3.0, 0.1])),
                               [1.0, 0.1], atol=1e-7)


def test_filtered_full_throttle_keeps_the_headway(hf):
    """Straight lane, the leader at constant speed (the model exactly), no lane change."""
    model = hf.Headway()
    scene = ((1, 100.0, 25.0), [(1, 160.0, 20.0)])  # d = 55 m: b = 28 m at the start

    def drive(filtered):
        env = hf.make_env()
        on_scene(env, *scene)
        if filtered:
            env = hf.wrap(env, hf.headway_filter(model, hf.acceleration_range(env)))
        obs, _ = env.reset(seed=0)
        barriers, infos = [model.barrier(hf.obs_to_state(obs, 3))], []
        for _ in range(40):  # 8 s at 5 Hz
            obs, _, terminated, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
            barriers.append(model.barrier(hf.obs_to_state(obs, 3)))
            infos.append(info)
            if terminated:
                break
        env.close()
        return np.array(barriers), infos

    b, infos = drive(filtered=True)
    assert len(b) == 41 and not infos[-1]["crashed"]
    # forward Euler with the control held for dt: b_{k+1} >= (1 - p dt) b_k >= 0
    assert b.min() >= -1e-3, b.min()
    sf = [i["safety_filter"] for i in infos]
    assert all(s["feasible"] and s["certified"] for s in sf)
    assert any(s["intervened"] for s in sf)
    assert all(abs(s["u"][0]) <= 5.0 + 1e-9 for s in sf)
    b_free, infos_free = drive(filtered=False)
    assert b_free.min() < 0.0  # without the filter full throttle enters b < 0 (and crashes)
    assert infos_free[-1]["crashed"]


def test_a_rear_end_into_the_modelled_leader_is_covered(hf):
    model = hf.Headway()
    env = hf.make_env()
    on_scene(env, (1, 100.0, 30.0), [(1, 160.0, 10.0), (0, 130.0, 30.0)])
    obs, _ = env.reset(seed=0)
    unwrapped = env.unwrapped
    history = deque(maxlen=5)
    for _ in range(40):
        history.append(hf.snapshot(unwrapped, obs, model, history[-1] if history else None, 3))
        obs, _, terminated, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        if terminated:
            break
    assert info["crashed"]
    why = hf.classify_collision(unwrapped, history)
    assert why["cause"] == "modelled_leader" and why["seen_as_leader"]
    assert why["leader_entry"] == "initial" and why["leader_first_b"] >= 0.0
    env.close()
