import pytest
import torch
from torch import nn

from abnet.data import NormStats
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
def test_every_member_gets_its_own_noisy_copy(robot_data, shared):
    env, data = robot_data
    test = pick_test(data)
    policy = Replay(test.labels, copies=3)
    evaluate(policy, env, test, data.input_stats(), runs=2, steps=5,
             noise=InputNoise(0.1, shared=shared))
    z = policy.seen[0]
    same = torch.equal(z[0], z[1]) and torch.equal(z[1], z[2])
    assert same is shared
    assert not torch.equal(z[0, 0], z[0, 1])  # runs always differ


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
