import copy
import pickle
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.registration import registry
from gymnasium.utils.env_checker import check_env

from abnet.envs import (
    GYM_ENVS,
    BatchedEnv,
    DrivingConfig,
    DrivingEnv,
    DrivingGymEnv,
    GymEnv,
    Manipulator,
    ManipulatorGymEnv,
    Robot2D,
    Robot2DGymEnv,
    register_gym_envs,
)

MAKERS = [Robot2DGymEnv, ManipulatorGymEnv, DrivingGymEnv]
IDS = ["abnet/Robot2D-v0", "abnet/Manipulator-v0", "abnet/Driving-v0"]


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
        out = [obs.ravel()]
        for _ in range(5):
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            out += [obs.ravel(), np.array([reward]), info["min_barrier"]]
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
    env.reset(seed=1)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\), received \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="call reset"):
        Robot2DGymEnv().step(np.zeros(2))
    with pytest.raises(TypeError, match="env must be a BatchedEnv"):
        GymEnv("robot2d")
    with pytest.raises(ValueError, match="max_episode_steps must be a positive int"):
        Robot2DGymEnv(max_episode_steps=0)


def test_registration_adds_the_ids(monkeypatch):
    for env_id in IDS:
        monkeypatch.delitem(registry, env_id)
    assert register_gym_envs() == tuple(IDS) == tuple(GYM_ENVS)
    for env_id, cls in zip(IDS, MAKERS, strict=True):
        spec = registry[env_id]
        assert spec.namespace == "abnet" and spec.version == 0
        assert spec.entry_point == f"abnet.envs._gym:{cls.__name__}"
        assert spec.max_episode_steps == cls().max_episode_steps  # the wrapper's own horizon
        assert isinstance(gymnasium.make(env_id).unwrapped, cls)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second call re-registers nothing (no override warning)
        assert register_gym_envs() == tuple(IDS)
    assert all(registry[i].entry_point == GYM_ENVS[i][0] for i in IDS)


def test_make_with_the_module_prefix():
    # gymnasium 1.x: "module:id" imports the module, whose import registers the ids
    env = gymnasium.make("abnet.envs:abnet/Robot2D-v0")
    assert isinstance(env.unwrapped, Robot2DGymEnv)


@pytest.mark.parametrize("env_id", IDS)
def test_registered_env_passes_check_env(env_id):
    env = gymnasium.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float64 / non-normalised box recommendations
        check_env(env.unwrapped)
    env.close()


def test_driving_render_mode_passes_check_env():
    env = gymnasium.make("abnet/Driving-v0", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(env.render(), obs)


@pytest.mark.parametrize("env_id", IDS)
def test_registered_env_shapes_and_seeding(env_id):
    def run(seed):
        env = gymnasium.make(env_id)
        obs, info = env.reset(seed=seed)
        assert obs.shape == env.observation_space.shape and obs.dtype == env.observation_space.dtype
        assert env.observation_space.contains(obs)
        assert info["barrier"].shape == info["min_barrier"].shape
        env.action_space.seed(seed)
        out = [obs.ravel().astype(np.float64)]
        for _ in range(3):
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            assert obs.shape == env.observation_space.shape and env.observation_space.contains(obs)
            assert isinstance(reward, float) and isinstance(term, bool) and isinstance(trunc, bool)
            out += [obs.ravel().astype(np.float64), [reward], info["state"]]
        return np.concatenate(out)

    a, b, c = run(5), run(5), run(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_driving_observation_is_the_camera_image():
    env = DrivingGymEnv()
    obs, info = env.reset(seed=0)
    cfg = env.env.config
    assert obs.shape == (cfg.camera.height, cfg.camera.width, 3) == (45, 155, 3)
    assert obs.dtype == np.uint8
    frame = env.env.render(torch.as_tensor(info["state"], dtype=torch.float32)[None])[0]
    np.testing.assert_array_equal(obs, np.rint(frame.permute(1, 2, 0).numpy() * 255))
    np.testing.assert_array_equal(env.action_space.low, [-4.0, -1.0])
    np.testing.assert_array_equal(env.action_space.high, [4.0, 1.0])
    # the image changes as the car moves, and an action beyond the bounds is clipped
    obs2, *_ , info2 = env.step(np.array([100.0, 0.0]))
    twin = DrivingGymEnv()
    twin.reset(seed=0)
    *_, info3 = twin.step(np.array([4.0, 0.0]))
    np.testing.assert_array_equal(info2["state"], info3["state"])
    assert not np.array_equal(obs, obs2)


def test_driving_straight_ahead_hits_the_parked_car():
    # a straight road, the car on its centre line heading along it: |d0| <= 1.5 < R = 2
    env = DrivingGymEnv(config=DrivingConfig(max_curvature=0.0, ego_offset=0.0, heading_error=0.0))
    env.reset(seed=1)
    total = 0.0
    for _ in range(env.max_episode_steps):
        _, reward, term, trunc, info = env.step(np.zeros(2))
        total += reward
        if term or trunc:
            break
    assert term and info["collision"] and not info["goal_reached"]
    assert info["min_barrier"][0] < 0 <= info["goal_distance"]
    assert total == pytest.approx(info["state"][0], rel=1e-5)  # reward: progress along the lane


def test_driving_passing_an_offset_car_reaches_the_goal():
    cfg = DrivingConfig(obstacle_offset=(3.0, 3.5), radius=1.0)  # parked at the road edge
    env = DrivingGymEnv(config=cfg)
    obs, info = env.reset(seed=3)
    start = info["goal_distance"]
    total = 0.0
    for _ in range(env.max_episode_steps):
        _, reward, term, trunc, info = env.step(np.zeros(2))
        total += reward
        if term or trunc:
            break
    assert term and info["goal_reached"] and not info["collision"] and not info["off_road"]
    assert info["goal_distance"] <= 0 < info["min_barrier"][0]
    assert total == pytest.approx(start - info["goal_distance"], rel=1e-6)


def test_driving_off_road_terminates():
    env = DrivingGymEnv(config=DrivingConfig(obstacle_distance=(60.0, 70.0)))
    env.reset(seed=0)
    for _ in range(env.max_episode_steps):
        _, _, term, trunc, info = env.step(np.array([0.0, 1.0]))  # steer left, hard
        if term or trunc:
            break
    assert term and info["off_road"] and info["edge_distance"] < 0 and not info["collision"]


def test_driving_divergence_truncation_and_errors():
    env = DrivingGymEnv(max_episode_steps=2)
    _, info0 = env.reset(seed=4)
    obs, reward, term, trunc, info = env.step(np.array([np.nan, 0.0]))
    assert term and not trunc and info["diverged"] and reward == 0.0
    np.testing.assert_array_equal(info["state"], info0["state"])  # the last finite state
    env.reset(seed=4)
    assert not env.step(np.zeros(2))[3]
    assert env.step(np.zeros(2))[3]
    env.reset(seed=4)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\), received \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="call reset"):
        DrivingGymEnv().step(np.zeros(2))
    with pytest.raises(ValueError, match="max_episode_steps must be a positive int"):
        DrivingGymEnv(max_episode_steps=0)
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array'"):
        DrivingGymEnv(render_mode="human")
    with pytest.raises(TypeError, match="config must be a DrivingConfig"):
        DrivingGymEnv(config={"dt": 0.1})
    assert DrivingGymEnv().render() is None


@pytest.mark.parametrize("env_id", IDS)
def test_make_with_render_mode_none(env_id):
    # RL libraries pass render_mode=None explicitly
    env = gymnasium.make(env_id, render_mode=None)
    assert env.unwrapped.render_mode is None
    env.reset(seed=0)
    assert env.render() is None
    env.step(env.action_space.sample())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float64 / non-normalised box recommendations
        check_env(env.unwrapped)  # the render check included


def _trajectory(env, actions):
    out = []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, reward, terminated, truncated, info["state"], info["min_barrier"]))
        if terminated or truncated:
            break
    obs, info = env.reset()  # unseeded: the next draws of the copied generator
    return [*out, (obs, info["state"])]


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("clone", ["pickle", "deepcopy"])
def test_a_copied_env_continues_identically(env_id, clone):
    env = gymnasium.make(env_id)
    env.reset(seed=7)
    env.action_space.seed(7)
    for _ in range(3):
        env.step(env.action_space.sample())
    twin = (pickle.loads(pickle.dumps(env)) if clone == "pickle" else copy.deepcopy(env))
    assert twin.unwrapped is not env.unwrapped
    assert np.array_equal(twin.action_space.sample(), env.action_space.sample())  # same RNG
    actions = [env.action_space.sample() for _ in range(4)]
    _assert_same(_trajectory(twin, actions), _trajectory(env, actions))


def test_an_ended_episode_stays_ended_in_a_copy():
    env = Robot2DGymEnv(max_episode_steps=1)
    env.reset(seed=0)
    assert env.step(np.zeros(2))[3]
    twin = pickle.loads(pickle.dumps(env))
    with pytest.raises(RuntimeError, match=r"the episode has ended; call reset\(\)"):
        twin.step(np.zeros(2))


@pytest.mark.parametrize("make", [Robot2D, Manipulator, DrivingEnv])
@pytest.mark.parametrize("clone", ["pickle", "deepcopy"])
def test_batched_envs_pickle_and_deepcopy(make, clone):
    env = make()
    if isinstance(env, DrivingEnv):
        x, _ = env.reset(3, seed=0)
        u = torch.tensor([[1.0, 0.1], [0.0, -0.2], [-1.0, 0.0]], dtype=env.dtype)
    else:
        x = env.initial_state(3, generator=torch.Generator().manual_seed(0))
        u = torch.tensor([[1.0, 0.5], [-0.5, 2.0], [0.0, -1.0]], dtype=env.dtype)
    twin = pickle.loads(pickle.dumps(env)) if clone == "pickle" else copy.deepcopy(env)
    assert twin is not env
    x1, info1 = env.step(x, u)
    x2, info2 = twin.step(x, u)
    torch.testing.assert_close(x2, x1, rtol=0, atol=0)
    torch.testing.assert_close(info2.min_barrier, info1.min_barrier, rtol=0, atol=0)
    if isinstance(env, DrivingEnv):
        torch.testing.assert_close(twin.render(x1), env.render(x1), rtol=0, atol=0)
    else:  # the constraints (the HOCBF's b_j) travel with the env
        b = torch.stack([con(x1) for con in twin.constraints], dim=-1)
        torch.testing.assert_close(b, env.barrier(x1), rtol=0, atol=0)


def test_async_vector_env_of_two():
    def make():
        return gymnasium.make("abnet/Robot2D-v0")

    sync = gymnasium.vector.SyncVectorEnv([make, make])
    vec = gymnasium.vector.AsyncVectorEnv([make, make])
    try:
        obs_a, _ = vec.reset(seed=[3, 4])
        obs_b, _ = sync.reset(seed=[3, 4])
        np.testing.assert_array_equal(obs_a, obs_b)
        actions = np.array([[0.5, 1.0], [-0.5, 0.0]])
        for _ in range(3):
            obs_a, reward_a, *_ = vec.step(actions)
            obs_b, reward_b, *_ = sync.step(actions)
            np.testing.assert_array_equal(obs_a, obs_b)
            np.testing.assert_array_equal(reward_a, reward_b)
    finally:
        vec.close()
        sync.close()


def test_reset_options_and_actions_that_are_accepted():
    env = Robot2DGymEnv(max_episode_steps=np.int64(5), substeps=np.int64(2))
    assert (env.max_episode_steps, env.substeps) == (5, 2)
    for options in (None, {}, {"goal": None}):
        env.reset(seed=0, options=options)
    drawn = env.reset(seed=0)[0][-1]
    assert env.reset(seed=0, options={"goal": None})[0][-1] == drawn
    assert env.reset(seed=0, options={"goal": 2.5})[0][-1] == 2.5  # a plain number: goal_dim 1
    assert env.reset(seed=0, options={"goal": np.array([-209.5])})[0][-1] == -209.5  # < 210
    assert env.reset(seed=0, options={"goal": torch.tensor([3])})[0][-1] == 3.0
    # a float32 torch tensor, a list of ints and a float64 array are the same action
    steps = []
    for action in (torch.tensor([1.0, -2.0]), [1, -2], np.array([1.0, -2.0])):
        env.reset(seed=0)
        steps.append(env.step(action)[4]["state"])
    np.testing.assert_array_equal(steps[0], steps[1])
    np.testing.assert_array_equal(steps[1], steps[2])
    arm = ManipulatorGymEnv()
    obs, _ = arm.reset(seed=0, options={"goal": (-4.0, 1.5)})  # the mirrored layout's goals
    np.testing.assert_array_equal(obs[-2:], [-4.0, 1.5])
    DrivingGymEnv().reset(seed=0, options={})


def test_the_goal_bounds_of_an_env_without_a_goal_range():
    class Open(Robot2D):  # a user's env that keeps the base class's unbounded goal range
        goal_range = BatchedEnv.goal_range

    env = GymEnv(Open())
    assert env.env.goal_range == ((-np.inf,), (np.inf,))
    assert env.reset(seed=0, options={"goal": [1e6]})[0][-1] == 1e6
    with pytest.raises(ValueError, match=r"options\['goal'\] must be finite"):
        env.reset(seed=0, options={"goal": [np.inf]})
