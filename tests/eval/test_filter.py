import pytest
import torch

from abnet.data import select_test_trajectory as pick_test
from abnet.envs import Robot2D
from abnet.eval import InputFilter, InputNoise, evaluate
from abnet.experts import generate_dataset

from .test_closed_loop import Replay


@pytest.fixture(scope="module")
def robot_data():
    env = Robot2D()
    return env, generate_dataset(env, n_trajectories=2, steps=40, seed=0)


def test_the_filter_is_exponential_smoothing_of_the_drawn_inputs(robot_data):
    # the replayed labels drive the same states either way, so both runs draw the same noise
    env, data = robot_data
    test, stats = pick_test(data), data.input_stats()
    noise = InputNoise(0.1, shared=False)
    raw, smooth = Replay(test.labels, copies=3), Replay(test.labels, copies=3)
    evaluate(raw, env, test, stats, runs=4, steps=20, noise=noise, seed=3)
    res = evaluate(smooth, env, test, stats, runs=4, steps=20, noise=noise, seed=3,
                   input_filter=InputFilter(0.7))
    assert res.settings["alpha"] == 0.7
    torch.testing.assert_close(smooth.seen[0], raw.seen[0], rtol=0, atol=0)
    expected = raw.seen[0]
    for t in range(1, 20):
        expected = 0.7 * expected + 0.3 * raw.seen[t]
        torch.testing.assert_close(smooth.seen[t], expected, rtol=1e-12, atol=1e-12)
    # a second test starts the filter afresh
    again = Replay(test.labels, copies=3)
    filt = InputFilter(0.7)
    evaluate(again, env, test, stats, runs=4, steps=3, noise=noise, seed=3, input_filter=filt)
    evaluate(again, env, test, stats, runs=4, steps=3, noise=noise, seed=3, input_filter=filt)
    torch.testing.assert_close(again.seen[3], raw.seen[0], rtol=0, atol=0)


def test_the_filter_cuts_white_noise_variance_by_its_formula():
    g = torch.Generator().manual_seed(0)
    filt, state, out = InputFilter(0.8), None, []
    for _ in range(4000):
        state = filt.step(state, torch.randn(1, 200, 1, generator=g, dtype=torch.float64))
        out.append(state)
    var = torch.stack(out[100:]).var()
    assert float(var) == pytest.approx((1 - 0.8) / (1 + 0.8), rel=0.03)
    z = torch.ones(1, 2, 3)
    assert InputFilter(0.0).step(z * 5, z) is z


@pytest.mark.parametrize("alpha", [-0.1, 1.0, float("nan"), True, "0.5"])
def test_bad_alpha_is_refused(alpha):
    with pytest.raises(ValueError, match="alpha must be a number in"):
        InputFilter(alpha)


def test_evaluate_refuses_another_filter_type(robot_data):
    env, data = robot_data
    test = pick_test(data)
    with pytest.raises(TypeError, match="input_filter must be an InputFilter"):
        evaluate(Replay(test.labels, 1), env, test, data.input_stats(), runs=1, steps=2,
                 input_filter=0.8)
    with pytest.raises(ValueError, match="previous must have the shape"):
        InputFilter(0.5).step(torch.zeros(1, 2, 3), torch.zeros(1, 3, 3))


def test_the_predictive_filter_follows_a_moving_state_without_lag(robot_data):
    # without noise the dynamics move the estimate exactly where the state goes; the plain
    # low-pass lags behind it
    env, data = robot_data
    test, stats = pick_test(data), data.input_stats()
    clean = Replay(test.labels, copies=2)
    evaluate(clean, env, test, stats, runs=2, steps=25, noise=InputNoise(0.0))
    for predict, lag in ((True, False), (False, True)):
        seen = Replay(test.labels, copies=2)
        res = evaluate(seen, env, test, stats, runs=2, steps=25, noise=InputNoise(0.0),
                       input_filter=InputFilter(0.8, predict=predict))
        gap = max(float((a - b).abs().max()) for a, b in zip(seen.seen, clean.seen,
                                                                strict=True))
        assert (gap > 1e-3) if lag else (gap < 1e-12), (predict, gap)
        assert res.settings["input_filter"] == ("predictive" if predict else "lowpass")
    with pytest.raises(TypeError, match="predict must be a bool"):
        InputFilter(0.5, predict=1)
