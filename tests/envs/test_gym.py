import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from abnet.envs import GymEnv, ManipulatorGymEnv, Robot2D, Robot2DGymEnv

MAKERS = [Robot2DGymEnv, ManipulatorGymEnv]


@pytest.mark.parametrize("make", MAKERS)
def test_check_env(make):
    env = make()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float64 / non-normalised box recommendations
        check_env(env, skip_render_check=True)


@pytest.mark.parametrize("make", MAKERS)
def test_seeded_determinism(make):
    def run(seed):
        env = make()
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(5):
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            out += [obs, np.array([reward]), info["min_barrier"]]
        return np.concatenate(out)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_robot_step_info_and_goal_option():
    env = Robot2DGymEnv(substeps=4)
    obs, info = env.reset(seed=0, options={"goal": [2.5]})
    np.testing.assert_allclose(obs, [5.0, 15.0, 0.0, 2.0, 2.5])
    assert info["barrier"].shape == (1,)
    obs, reward, term, trunc, info = env.step(np.zeros(2))
    np.testing.assert_allclose(obs[:4], [5.2, 15.0, 0.0, 2.0])
    assert info["min_barrier"][0] <= info["barrier"][0]
    assert not term and not trunc and reward > 0  # moving toward (64, 17.5)
    assert info["goal_distance"] == pytest.approx(np.hypot(64 - 5.2, 2.5), rel=1e-12)


def test_collision_terminates():
    env = GymEnv(Robot2D(start=(30.0, 15.0, 0.0, 10.0)), max_episode_steps=50)
    env.reset(seed=0)
    for _ in range(5):
        _, _, term, _, info = env.step(np.zeros(2))
        if term:
            break
    assert term and info["collision"] and info["min_barrier"][0] < 0


def test_truncation_and_errors():
    env = Robot2DGymEnv(max_episode_steps=2)
    env.reset(seed=1)
    assert not env.step(np.zeros(2))[3]
    assert env.step(np.zeros(2))[3]
    with pytest.raises(ValueError, match=r"action must have shape \(2,\), received \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="call reset"):
        Robot2DGymEnv().step(np.zeros(2))
    with pytest.raises(TypeError, match="env must be a BatchedEnv"):
        GymEnv("robot2d")
    with pytest.raises(ValueError, match="max_episode_steps must be a positive int"):
        Robot2DGymEnv(max_episode_steps=0)
