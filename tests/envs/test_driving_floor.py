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
