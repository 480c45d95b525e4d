import math

import pytest
import torch
from torch import nn

from abnet.data import NormStats, ReferenceTrajectory
from abnet.data import select_test_trajectory as pick_test
from abnet.envs import Robot2D
from abnet.eval import InputNoise, NoiseMode, evaluate
from abnet.experts import generate_dataset


@pytest.fixture(scope="module")
def robot_data():
    env = Robot2D()
    return env, generate_dataset(env, n_trajectories=2, steps=40, seed=0)


class Replay(nn.Module):
    """Plays back the test labels step by step and records its inputs."""

    def __init__(self, labels, copies):
        super().__init__()
        self.labels = labels
        self.input_copies = copies
        self.seen = []
        self.dummy = nn.Parameter(torch.zeros(1, dtype=torch.float64))

    def forward(self, x, z):
        self.seen.append(z.clone())
        u = self.labels[len(self.seen) - 1]
        return u.expand(x.shape[0], -1)


def test_replaying_the_labels_reproduces_the_expert(robot_data):
    env, data = robot_data
    test = pick_test(data)
    stats = data.input_stats()
    policy = Replay(test.labels, copies=3)
    res = evaluate(policy, env, test, stats, runs=4, noise=InputNoise(0.0), substeps=4)
    m = res.metrics
    assert m.mse == pytest.approx(0.0, abs=1e-24)  # time-aligned with the labels
    assert m.uncertainty == pytest.approx((0.0, 0.0), abs=1e-12)
    torch.testing.assert_close(res.states[:-1, 0], test.states, rtol=1e-9, atol=1e-9)
    b = env.barrier(test.states).min()
    assert m.safety == pytest.approx(min(float(b), float(res.barrier.min())))
    assert m.crash_rate == 0.0 and res.settings["steps"] == 40
    assert res.controls.shape == (40, 4, 2) and res.states.shape == (41, 4, 4)
    # noise-free copies are the normalised observation of the true state
    z0 = policy.seen[0]
    assert z0.shape == (3, 4, 5)
    torch.testing.assert_close(z0[1], stats.normalize(env.observation(test.x0, test.goal))
                               .expand(4, 5))


@pytest.mark.parametrize("shared", [False, True])
def test_shared_draws_give_every_member_one_input_per_member_draws_differ(robot_data, shared):
    env, data = robot_data
    test = pick_test(data)
    policy = Replay(test.labels, copies=3)
    res = evaluate(policy, env, test, data.input_stats(), runs=2, steps=5,
                   noise=InputNoise(0.1, shared=shared))
    for z in policy.seen:
        same = torch.equal(z[0], z[1]) and torch.equal(z[1], z[2])
        assert same is shared
        assert not torch.equal(z[0, 0], z[0, 1])  # runs always differ
    assert res.settings["shared_noise"] is shared
    assert res.settings["noise_members"] == ("shared" if shared else "per member")


def test_the_default_noise_is_one_draw_per_step_for_the_whole_model(robot_data):
    env, data = robot_data
    test = pick_test(data)
    policy, per_member = Replay(test.labels, copies=3), Replay(test.labels, copies=3)
    res = evaluate(policy, env, test, data.input_stats(), runs=2, steps=5)  # noise=None
    evaluate(per_member, env, test, data.input_stats(), runs=2, steps=5,
             noise=InputNoise(shared=False))
    assert res.settings["shared_noise"] is True and res.settings["noise"] == 0.1
    for z, other in zip(policy.seen, per_member.seen, strict=True):
        assert torch.equal(z[0], z[1]) and torch.equal(z[1], z[2])
        assert not torch.equal(other[0], other[1])


def test_uniform_noise_is_relative_to_the_raw_input():
    obs = torch.tensor([[10.0, -2.0, 0.0, 5.0]], dtype=torch.float64).expand(2000, 4)
    mean = torch.tensor([1.0, 0.0, 0.0, 2.0], dtype=torch.float64)
    std = torch.tensor([2.0, 1.0, 1.0, 4.0], dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    z = InputNoise(0.1, "uniform").apply(obs, mean, std, 3, gen)
    raw = z * std + mean
    rel = (raw - obs) / obs.abs().clamp_min(1e-12)
    assert rel[..., [0, 1, 3]].abs().max() <= 0.1 + 1e-12
    assert rel[..., [0, 1, 3]].abs().max() > 0.09  # the whole range is used
    torch.testing.assert_close(raw[..., 2], torch.zeros_like(raw[..., 2]))  # zero input stays
    g = InputNoise(0.1, NoiseMode.GAUSSIAN).apply(obs, mean, std, 3, gen)
    eps = g - (obs - mean) / std
    assert eps.std().item() == pytest.approx(0.1, rel=0.05)


def test_noise_and_evaluate_errors(robot_data):
    env, data = robot_data
    test = pick_test(data)
    with pytest.raises(ValueError, match="noise mode must be one of 'uniform', 'gaussian'"):
        InputNoise(0.1, "laplace")
    with pytest.raises(ValueError, match="level must be a non-negative number"):
        InputNoise(-0.1)
    policy = Replay(test.labels, copies=1)
    with pytest.raises(ValueError, match=r"steps must be an int in \[1, 40\]"):
        evaluate(policy, env, test, NormStats(torch.zeros(5), torch.ones(5)), steps=41)
    with pytest.raises(ValueError, match="runs must be a positive int"):
        evaluate(policy, env, test, NormStats(torch.zeros(5), torch.ones(5)), runs=0)


def test_overtime_runs_past_the_labels_but_compares_only_them(robot_data):
    env, data = robot_data
    test = pick_test(data)
    stats = data.input_stats()
    policy = Replay(torch.cat([test.labels, test.labels[-1:].expand(20, -1)]), copies=1)
    res = evaluate(policy, env, test, stats, runs=3, noise=InputNoise(0.0), overtime=0.5,
                   goal_tol=0.5)
    assert res.settings["steps"] == 40 and res.settings["run_steps"] == 60
    assert res.controls.shape == (60, 3, 2) and res.states.shape == (61, 3, 4)
    assert res.metrics.mse == pytest.approx(0.0, abs=1e-24)  # only the 40 labelled steps
    torch.testing.assert_close(res.states[:40, 0], test.states, rtol=1e-9, atol=1e-9)
    # the goal counts over the whole run: the replayed expert keeps going toward it
    far = env.goal_distance(res.states[:41], test.goal.expand(41, 3, -1)).amin(0)
    torch.testing.assert_close(res.goal_distance, env.goal_distance(
        res.states, test.goal.expand(61, 3, -1)).amin(0))
    assert bool((res.goal_distance < far).all())
    with pytest.raises(ValueError, match=r"overtime must be a number in \[0, 10\]"):
        evaluate(policy, env, test, stats, overtime=-1.0)


class Constant(nn.Module):
    """Outputs zero controls, or ``bad`` for run 0 from step ``after`` on."""

    input_copies = 1

    def __init__(self, bad=None, after=0):
        super().__init__()
        self.bad, self.after, self.t = bad, after, 0
        self.dummy = nn.Parameter(torch.zeros(1, dtype=torch.float64))

    def forward(self, x, z):
        u = torch.zeros(x.shape[0], 2, dtype=x.dtype)
        if self.bad is not None and self.t >= self.after:
            u[0] = self.bad
        self.t += 1
        return u


def _straight_line_test(x0, steps):
    f64 = torch.float64
    x0 = torch.tensor(x0, dtype=f64)
    return ReferenceTrajectory(0, x0, torch.zeros(1, dtype=f64), x0.expand(steps, 4).clone(),
                               torch.zeros(steps, 5, dtype=f64), torch.zeros(steps, 2, dtype=f64))


_UNIT = NormStats(torch.zeros(5, dtype=torch.float64), torch.ones(5, dtype=torch.float64))


def test_crash_between_samples_is_in_safety_and_crash_rate():
    # 20 m/s along y = 20.95 past the obstacle (40, 15, r = 6): the samples at x = 39 and 41
    # are outside (b = 0.4025) but the sub-steps at x = 39.5 .. 40.5 are inside (b < 0).
    env = Robot2D()
    test = _straight_line_test((39.0, 20.95, 0.0, 20.0), 2)
    res = evaluate(Constant(), env, test, _UNIT, runs=2, noise=InputNoise(0.0), substeps=4)
    m = res.metrics
    assert float(res.barrier.min()) == pytest.approx(0.4025, abs=1e-9)  # control steps only
    expected = min(float(res.barrier.min()), float(res.substep_barrier.min()))
    assert expected < 0
    assert m.safety == pytest.approx(expected)
    assert m.conservativeness_mean == pytest.approx(expected)
    assert m.crash_rate == 1.0 and m.diverged_rate == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_model_output_is_a_diverged_crash(robot_data, bad):
    env, data = robot_data
    test = pick_test(data)
    res = evaluate(Constant(bad, after=3), env, test, data.input_stats(), runs=4, steps=10,
                   noise=InputNoise(0.0))
    m = res.metrics
    assert m.diverged_rate == 0.25
    assert m.crash_rate >= 0.25
    assert m.safety == -math.inf and not m.safety >= 0
    assert res.to_dict()["diverged_rate"] == 0.25
    # the other runs are unaffected: same minimum as a clean evaluation
    clean = evaluate(Constant(), env, test, data.input_stats(), runs=4, steps=10,
                     noise=InputNoise(0.0))
    torch.testing.assert_close(res.barrier[:, 1:], clean.barrier[:, 1:])


def test_noise_that_overflows_the_model_input_is_refused(robot_data):
    env, data = robot_data
    test = pick_test(data)

    class Float32(Constant):
        def __init__(self):
            super().__init__()
            self.dummy = nn.Parameter(torch.zeros(1))  # the model runs in float32

    with pytest.raises(ValueError, match=r"noise level 1e\+300 makes the model input non-finite"):
        evaluate(Float32(), env, test, data.input_stats(), runs=2, steps=3,
                 noise=InputNoise(1e300))


def test_a_test_can_give_the_models_qp_the_constraints_of_another_env(robot_data):
    from abnet.models import build_policy
    from abnet.tasks import get_task

    env, data = robot_data
    test = pick_test(data)
    task = get_task("robot2d")
    # an obstacle on the straight path from the start, which the training env does not have
    moved = Robot2D(obstacles=((11.0, 15.0, 2.0),))
    torch.manual_seed(0)
    dfb = build_policy("dfb", task.hocbf(env), 5, hidden=(16,), heads=1).double()
    kw = dict(runs=4, noise=InputNoise(0.0), seed=0)
    blind = evaluate(dfb, moved, test, _UNIT, **kw)
    seen = evaluate(dfb, moved, test, _UNIT, hocbf=task.hocbf(moved), **kw)
    # the same weights in a model built on the moved obstacle's HOCBF: the same runs
    rebuilt = build_policy("dfb", task.hocbf(moved), 5, hidden=(16,), heads=1).double()
    rebuilt.load_state_dict(dfb.state_dict())
    own = evaluate(rebuilt, moved, test, _UNIT, **kw)
    assert torch.equal(seen.controls, own.controls)
    assert blind.metrics.crash_rate == 1.0  # its filter guards the obstacle at (40, 15)
    assert seen.metrics.crash_rate == 0.0 and seen.metrics.safety >= 0
