"""Bad inputs to the simulators and their Gymnasium wrappers: a clear error or a flagged result.

Non-finite states and controls are not refused by the batched ``step`` (one diverged run must
not stop a batch): they are flagged in ``StepInfo.diverged``. The Gymnasium wrappers end the
episode with ``info["diverged"]``.
"""

import math

import numpy as np
import pytest
import torch

from abnet.envs import (
    DrivingEnv,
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
    with pytest.raises(ValueError, match="goal_tolerance must be positive, received nan"):
        Robot2DGymEnv(goal_tolerance=math.nan)
