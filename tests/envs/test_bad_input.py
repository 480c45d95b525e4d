"""Bad inputs to the simulators and their Gymnasium wrappers: a clear error or a flagged result.

Non-finite states and controls are not refused by the batched ``step`` (one diverged run must
not stop a batch): they are flagged in ``StepInfo.diverged``. The Gymnasium wrappers end the
episode with ``info["diverged"]``.
"""

import math
import re

import numpy as np
import pytest
import torch

from abnet.envs import (
    DrivingConfig,
    DrivingEnv,
    DrivingGymEnv,
    GymEnv,
    Manipulator,
    ManipulatorGymEnv,
    Robot2D,
    Robot2DGymEnv,
    StepInfo,
)

F64 = torch.float64
ENVS = [Robot2D, Manipulator]
GYMS = [Robot2DGymEnv, ManipulatorGymEnv]


def _batch(env, n=3):
    return env.initial_state(n, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("make", ENVS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_control_flags_only_that_run(make, bad):
    env = make()
    x = _batch(env)
    u = torch.zeros(3, 2, dtype=F64)
    u[1, 0] = bad
    x_next, info = env.step(x, u, substeps=2)
    assert info.diverged.tolist() == [False, True, False]
    assert bool(torch.isfinite(x_next[[0, 2]]).all())
    clean, clean_info = env.step(x, torch.zeros(3, 2, dtype=F64), substeps=2)
    torch.testing.assert_close(x_next[[0, 2]], clean[[0, 2]])
    assert not clean_info.diverged.any()


@pytest.mark.parametrize("make", ENVS)
def test_non_finite_state_is_flagged_and_not_safe(make):
    env = make()
    x = _batch(env)
    x[0, 0] = math.nan
    x[2, 1] = math.inf
    _, info = env.step(x, torch.zeros(3, 2, dtype=F64))
    assert info.diverged.tolist() == [True, False, True]
    assert bool(torch.isnan(info.min_barrier[0]).all())  # NaN < 0 is False: see diverged


def test_step_whose_barrier_overflows_is_flagged():
    env = Robot2D()
    x = torch.tensor([[5.0, 15.0, 0.0, 1e300], [5.0, 15.0, 0.0, 2.0]], dtype=F64)
    x_next, info = env.step(x, torch.zeros(2, 2, dtype=F64))
    assert bool(torch.isfinite(x_next).all())  # the state itself is still finite
    assert info.diverged.tolist() == [True, False]


@pytest.mark.parametrize("make", ENVS)
def test_step_shape_and_type_errors(make):
    env = make()
    x = _batch(env)
    with pytest.raises(ValueError, match=r"u's leading shape must broadcast against x's, "
                       r"received x \(3, \d\) and u \(2, 2\)"):
        env.step(x, torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 2\) \(control_dim\), "
                       r"received \(3, 3\)"):
        env.step(x, torch.zeros(3, 3, dtype=F64))
    with pytest.raises(TypeError, match="u must be a floating-point tensor"):
        env.step(x, torch.zeros(3, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="substeps must be a positive int, received 0"):
        env.step(x, torch.zeros(3, 2, dtype=F64), substeps=0)


def test_step_info_derives_diverged_from_the_barriers():
    info = StepInfo(barrier=torch.tensor([[1.0], [math.nan]]),
                    min_barrier=torch.tensor([[-math.inf], [0.5]]))
    assert info.diverged.tolist() == [True, True]
    ok = StepInfo(barrier=torch.tensor([[1.0]]), min_barrier=torch.tensor([[-1.0]]))
    assert ok.diverged.tolist() == [False]


def test_driving_env_nan_control_is_flagged():
    env = DrivingEnv()
    x, _ = env.reset(2, seed=0)
    u = torch.zeros(2, 2, dtype=x.dtype)
    u[0, 1] = math.nan
    _, info = env.step(x, u)
    assert info.diverged.tolist() == [True, False]


@pytest.mark.parametrize("make", GYMS)
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_gym_non_finite_action_terminates_as_diverged(make, bad):
    env = make()
    obs0, _ = env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    action[0] = bad
    obs, reward, terminated, truncated, info = env.step(action)
    assert terminated and not truncated and info["diverged"]
    assert not info["collision"] and not info["goal_reached"]
    assert reward == 0.0
    np.testing.assert_array_equal(obs, obs0)  # the state stays at its last finite value
    assert np.isfinite(info["barrier"]).all()
    # a finite action is not flagged
    env.reset(seed=0)
    assert env.step(np.zeros(env.action_space.shape))[4]["diverged"] is False


def test_gym_step_whose_simulation_overflows_terminates():
    env = GymEnv(Robot2D(start=(5.0, 15.0, 0.0, 1e300)))
    obs0, _ = env.reset(seed=0)
    obs, reward, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["diverged"] and reward == 0.0
    np.testing.assert_array_equal(obs, obs0)


@pytest.mark.parametrize("make", GYMS)
def test_gym_reset_and_action_errors(make):
    env = make()
    with pytest.raises(ValueError, match=r"options\['goal'\] must be finite"):
        env.reset(seed=0, options={"goal": [math.nan] * env.env.goal_dim})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\), received \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"action must have shape \(2,\), received \(1,\)"):
        env.step(np.zeros(1))


def test_gym_non_finite_start_state_and_bad_settings_are_refused():
    with pytest.raises(ValueError, match=r"the start state of Robot2D must be finite"):
        GymEnv(Robot2D(start=(5.0, math.nan, 0.0, 2.0))).reset(seed=0)
    with pytest.raises(ValueError, match="substeps must be a positive int, received 0"):
        Robot2DGymEnv(substeps=0)
    with pytest.raises(ValueError, match="goal_tolerance must be a positive finite number, "
                       "received nan"):
        Robot2DGymEnv(goal_tolerance=math.nan)


# ------------------------------------------------------------ the Gymnasium envs' edges
ALL_GYMS = [Robot2DGymEnv, ManipulatorGymEnv, DrivingGymEnv]


@pytest.mark.parametrize("make", GYMS)
@pytest.mark.parametrize("mode", ["rgb_array", "human", 3])
def test_gym_render_mode_other_than_none_is_refused(make, mode):
    with pytest.raises(ValueError, match=r"render_mode must be None \(metadata\['render_modes'\] "
                       rf"= \[\]\), received {mode!r}"):
        make(render_mode=mode)


def test_driving_gym_render_mode_error_lists_the_modes():
    with pytest.raises(ValueError, match=r"render_mode must be None or 'rgb_array' \(metadata"
                       r"\['render_modes'\] = \['rgb_array'\]\), received 'human'"):
        DrivingGymEnv(render_mode="human")


@pytest.mark.parametrize("make", ALL_GYMS)
@pytest.mark.parametrize("options", [[1, 2], "goal", 3.0])
def test_gym_reset_options_must_be_a_dict(make, options):
    with pytest.raises(TypeError, match=rf"options must be a dict or None, received "
                       rf"{type(options).__name__}"):
        make().reset(seed=0, options=options)


@pytest.mark.parametrize(("make", "known"), [(Robot2DGymEnv, "'goal'"),
                                             (ManipulatorGymEnv, "'goal'"),
                                             (DrivingGymEnv, "none")])
def test_gym_reset_unknown_option_keys_are_refused(make, known):
    with pytest.raises(ValueError, match=rf"unknown options \['start', 3\] \({make.__name__}"
                       rf"\.reset takes {known}\)"):
        make().reset(seed=0, options={"start": [0.0] * 4, 3: None})


@pytest.mark.parametrize("make", GYMS)
def test_gym_reset_goal_type_and_shape_errors(make):
    env = make()
    dim = env.env.goal_dim
    for goal in ([1 + 1j] * dim, ["a"] * dim, [None] * dim, [True] * dim):
        with pytest.raises(TypeError, match=rf"options\['goal'\] must be real numbers \(int or "
                           rf"float\) of shape \({dim},\), received "):
            env.reset(seed=0, options={"goal": goal})
    for goal in ([0.0] * (dim + 1), [[0.0] * dim], []):
        shape = np.shape(goal)
        with pytest.raises(ValueError, match=rf"options\['goal'\] must have shape \({dim},\) "
                           rf"\(goal_dim\), received {re.escape(str(shape))}"):
            env.reset(seed=0, options={"goal": goal})


ROBOT_GOALS = r"\[-210.0\] \.\. \[210.0\] \(the goal range \[-10.0\] \.\. \[10.0\]"
ARM_GOALS = (r"\[-42.05, -30.59\] \.\. \[48.88, 35.77\] \(the goal range \[1.25, 1.01\] "
             r"\.\. \[5.58, 4.17\]")


@pytest.mark.parametrize(("make", "goal", "bounds"), [
    (Robot2DGymEnv, [1e300], ROBOT_GOALS),
    (Robot2DGymEnv, [-210.5], ROBOT_GOALS),
    (ManipulatorGymEnv, [3.0, -1e300], ARM_GOALS),
    (ManipulatorGymEnv, [49.0, 2.0], ARM_GOALS),
])
def test_gym_reset_goal_far_outside_the_goal_range_is_refused(make, goal, bounds):
    with pytest.raises(ValueError, match=rf"options\['goal'\] must lie in {bounds} widened on "
                       rf"each side by 10 times its width\), received {re.escape(str(goal))}"):
        make().reset(seed=0, options={"goal": goal})


@pytest.mark.parametrize("make", ALL_GYMS)
def test_gym_horizon_bounds(make):
    for steps in (10**6 + 1, 10**9):
        with pytest.raises(ValueError, match=rf"max_episode_steps must be at most 1000000, "
                           rf"received {steps}"):
            make(max_episode_steps=steps)


@pytest.mark.parametrize("make", GYMS)
def test_gym_substeps_and_goal_tolerance_bounds(make):
    with pytest.raises(ValueError, match="substeps must be at most 1000, received 1000000000"):
        make(substeps=10**9)
    for tol in (math.inf, "0.5", True):
        with pytest.raises(ValueError, match=rf"goal_tolerance must be a positive finite number, "
                           rf"received {re.escape(repr(tol))}"):
            make(goal_tolerance=tol)


def test_driving_gym_substeps_bound():
    with pytest.raises(ValueError, match=r"config\.substeps must be at most 1000, received 10000"):
        DrivingGymEnv(config=DrivingConfig(substeps=10_000))
    with pytest.raises(ValueError, match=r"config\.substeps must be a positive int, received 2\.5"):
        DrivingGymEnv(config=DrivingConfig(substeps=2.5))


@pytest.mark.parametrize("make", ALL_GYMS)
def test_gym_action_type_errors(make):
    env = make()
    env.reset(seed=0)
    bad = [np.array([1 + 1j, 0.0]), torch.tensor([1 + 1j, 0.0]), ["a", "b"], [None, 0.0],
           np.array([True, False]), [[0.0], [0.0, 1.0]]]
    for action in bad:
        with pytest.raises(TypeError, match=r"action must be real numbers \(int or float\) of "
                           r"shape \(2,\), received "):
            env.step(action)
    # nothing was applied: the episode goes on from the start state
    assert env.step(np.zeros(2))[4]["diverged"] is False


@pytest.mark.parametrize("make", ALL_GYMS)
def test_gym_action_shape_errors(make):
    env = make()
    env.reset(seed=0)
    for shape in [(1, 2), (2, 1), ()]:
        with pytest.raises(ValueError, match=rf"action must have shape \(2,\), received "
                           rf"{re.escape(str(shape))}"):
            env.step(np.zeros(shape))


def _ended(make, how):
    """A fresh env whose episode ended: ``how`` is 'truncated', 'diverged' or 'collision'."""
    if how == "collision":  # straight ahead into the obstacle
        env = (GymEnv(Robot2D(start=(30.0, 15.0, 0.0, 10.0))) if make is Robot2DGymEnv else
               DrivingGymEnv(config=DrivingConfig(max_curvature=0.0, ego_offset=0.0,
                                                  heading_error=0.0)))
        env.reset(seed=1)
        while True:
            _, _, terminated, truncated, info = env.step(np.zeros(2))
            if terminated or truncated:
                assert terminated and info["collision"]
                return env
    env = make(max_episode_steps=1)
    env.reset(seed=0)
    action = np.zeros(2) if how == "truncated" else np.array([math.nan, 0.0])
    _, _, terminated, truncated, info = env.step(action)
    assert (truncated, terminated, info["diverged"]) == (
        (True, False, False) if how == "truncated" else (False, True, True))
    return env


@pytest.mark.parametrize(("make", "how"), [
    *((make, how) for make in ALL_GYMS for how in ("truncated", "diverged")),
    (Robot2DGymEnv, "collision"), (DrivingGymEnv, "collision")])
def test_gym_step_after_the_episode_ended_raises_until_reset(make, how):
    env = _ended(make, how)
    for _ in range(2):
        with pytest.raises(RuntimeError, match=r"the episode has ended; call reset\(\)"):
            env.step(np.zeros(2))
    env.reset(seed=1)
    assert env.step(np.zeros(2))[4]["diverged"] is False
