"""driving_lower_floor: the lower-penalty floor of the driving HOCBF from its initial states."""

import pytest
import torch

from abnet.cbf import lower_penalty_floor
from abnet.envs.driving import DrivingConfig, DrivingEnv, driving_hocbf, driving_lower_floor


def test_floor_is_the_sampled_floor_times_the_margin():
    floor = torch.tensor(driving_lower_floor(samples=512, seed=3, margin=1.0), dtype=torch.float64)
    env = DrivingEnv(dtype=torch.float64)
    x, sc = env.reset(512, seed=3)
    hocbf = driving_hocbf(sc.road, sc.obstacle, env.config.vehicle, lane_margin=1.0)
    torch.testing.assert_close(floor, lower_penalty_floor(hocbf, x))
    assert floor.shape == (3, 1)
    padded = torch.tensor(driving_lower_floor(samples=512, seed=3, margin=1.5), dtype=torch.float64)
    torch.testing.assert_close(padded, 1.5 * floor)
    # the nearest obstacle (20 m) at the highest speed (9 m/s): p_1 >= 2 v / (s0 - s) roughly
    assert 0.8 < floor[0, 0].item() < 2 * 9.0 / (20.0 - 2.0)


def test_default_floor_puts_unseen_initial_states_inside_c1():
    floor = torch.tensor(driving_lower_floor(), dtype=torch.float64)
    env = DrivingEnv(dtype=torch.float64)
    x, sc = env.reset(2000, seed=987)  # not the floor's samples
    hocbf = driving_hocbf(sc.road, sc.obstacle, env.config.vehicle, lane_margin=1.0)
    psi = hocbf.terms(x, floor.expand(2000, 3, 1)).psi_all
    assert (psi[..., 1] >= 0).all()
    obstacle_only = driving_lower_floor(lane_margin=None)
    assert len(obstacle_only) == 1 and obstacle_only[0] == tuple(floor[0].tolist())


def test_closer_obstacles_need_a_larger_floor():
    near = DrivingConfig(obstacle_distance=(10.0, 20.0))
    assert driving_lower_floor(near, samples=256)[0][0] > driving_lower_floor(samples=256)[0][0]


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"samples": 0}, "samples must be a positive int"),
    ({"samples": True}, "samples must be a positive int"),
    ({"margin": 0.9}, "margin must be a number >= 1"),
])
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        driving_lower_floor(**kwargs)


def test_given_states_are_put_inside_c1_too():
    # states nearer the obstacle than any initial state, inside the safe set
    env = DrivingEnv(dtype=torch.float64)
    x, sc = env.reset(256, seed=11)
    near = x.clone()
    near[:, 0] = sc.obstacle.s0 - 4.0  # 4 m before the parked car, at the initial speed
    near[:, 1] = sc.obstacle.d0 + torch.where(sc.obstacle.d0 > 0, -2.5, 2.5)
    base = torch.tensor(driving_lower_floor(samples=512, seed=3, margin=1.0), dtype=torch.float64)
    floor = torch.tensor(driving_lower_floor(samples=512, seed=3, margin=1.0, states=near,
                                             scenario=sc), dtype=torch.float64)
    hocbf = driving_hocbf(sc.road, sc.obstacle, env.config.vehicle, lane_margin=1.0)
    psi = hocbf.terms(near, floor.expand(256, 3, 1)).psi_all[..., 1]
    assert (psi >= -1e-9 * psi.abs().amax()).all()
    assert (floor >= base).all() and floor[0, 0] > 2 * base[0, 0]
    # at the base floor they were outside the obstacle's C_1
    assert (hocbf.terms(near, base.expand(256, 3, 1)).psi_all[:, 0, 1] < 0).any()
    # the floor is the larger of the two closed forms
    torch.testing.assert_close(floor, torch.maximum(base, lower_penalty_floor(hocbf, near)))


def test_given_states_outside_the_safe_set_are_left_out():
    env = DrivingEnv(dtype=torch.float64)
    x, sc = env.reset(8, seed=2)
    inside = x.clone()
    inside[:, 0] = sc.obstacle.s0 - 6.0
    crashed = inside.clone()
    crashed[:, 0], crashed[:, 1] = sc.obstacle.s0, sc.obstacle.d0  # b < 0
    both = torch.cat([inside, crashed])
    twice = sc.index(torch.arange(8).repeat(2))
    kw = dict(samples=64, seed=1, margin=1.0)
    assert driving_lower_floor(states=both, scenario=twice, **kw) == driving_lower_floor(
        states=inside, scenario=sc, **kw)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"states": torch.zeros(4, 5)}, "scenario .* is required with states"),
    ({"states": torch.zeros(4, 3), "scenario": "S4"}, r"states must be a tensor of shape \(N, 5\)"),
    ({"states": torch.zeros(3, 5), "scenario": "S4"}, r"one run per row of states \(3\), got 4"),
])
def test_bad_states(kwargs, match):
    if kwargs.get("scenario") == "S4":
        kwargs = {**kwargs, "scenario": DrivingEnv().reset(4, seed=0)[1]}
    with pytest.raises(ValueError, match=match):
        driving_lower_floor(samples=16, **kwargs)
