import math

import numpy as np
import pytest
import torch

from abnet.eval._metrics import (
    closed_loop_metrics,
    control_mse,
    control_uncertainty,
    crash_rate,
    diverged_runs,
    min_barrier,
    noise_spread,
)


def _runs():
    # T = 2 steps, N = 2 runs, q = 2 controls.
    controls = torch.tensor(
        [
            [[1.0, 0.0], [3.0, 2.0]],
            [[2.0, 1.0], [2.0, 5.0]],
        ]
    )
    labels = torch.tensor([[1.0, 1.0], [2.0, 2.0]])
    barrier = torch.tensor([[4.0, 3.0], [2.0, -1.0], [5.0, 0.5]])  # (T + 1, N)
    return controls, labels, barrier


def test_control_mse_hand_computed():
    controls, labels, _ = _runs()
    # run 0: errors (0, -1), (0, -1) -> (0 + 1 + 0 + 1) / 4 = 0.5
    # run 1: errors (2, 1), (0, 3) -> (4 + 1 + 0 + 9) / 4 = 3.5
    torch.testing.assert_close(control_mse(controls, labels), torch.tensor([0.5, 3.5]))


def test_uncertainty_is_time_mean_of_population_std_over_runs():
    controls, _, _ = _runs()
    # u1: t0 values (1, 3) std 1; t1 (2, 2) std 0 -> 0.5
    # u2: t0 (0, 2) std 1; t1 (1, 5) std 2 -> 1.5
    torch.testing.assert_close(control_uncertainty(controls), torch.tensor([0.5, 1.5]))


def test_min_barrier_and_crash_rate():
    _, _, barrier = _runs()
    torch.testing.assert_close(min_barrier(barrier), torch.tensor([2.0, -1.0]))
    assert crash_rate(torch.tensor([2.0, -1.0, 0.0, -0.1])) == 0.5
    # several constraints: minimum over j as well
    torch.testing.assert_close(min_barrier(torch.stack([barrier, barrier - 10], -1)),
                               torch.tensor([-8.0, -11.0]))


def test_closed_loop_metrics_hand_computed():
    controls, labels, barrier = _runs()
    sub = torch.tensor([[3.0, 2.0], [1.5, 0.2]])
    m = closed_loop_metrics(controls, labels, barrier, substep_barrier=sub,
                            reached=torch.tensor([True, False]))
    assert m.mse == pytest.approx(2.0)
    assert m.mse_std == pytest.approx(1.5)
    # per-run minimum over the step series (2, -1) and the sub-step series (1.5, 0.2):
    # (1.5, -1) -> SAFETY -1, CONSER. mean 0.25, std 1.25
    assert m.safety == pytest.approx(-1.0)
    assert m.conservativeness_mean == pytest.approx(0.25)
    assert m.conservativeness_std == pytest.approx(1.25)
    assert m.uncertainty == pytest.approx((0.5, 1.5))
    assert m.crash_rate == pytest.approx(0.5)
    assert m.diverged_rate == 0.0
    assert m.goal_rate == pytest.approx(0.5)
    d = m.to_dict()
    assert d["u1_uncertainty"] == pytest.approx(0.5) and d["u2_uncertainty"] == pytest.approx(1.5)
    assert "uncertainty" not in d and d["runs"] == 2


def test_crash_between_steps_counts_in_safety_conser_and_crash_rate():
    controls, labels, _ = _runs()
    barrier = torch.ones(3, 2)  # b >= 0 at every control step
    sub = torch.tensor([[1.0, -0.5], [1.0, 1.0]])  # run 1 crashes between two steps
    m = closed_loop_metrics(controls, labels, barrier, substep_barrier=sub)
    assert m.safety == -0.5 and m.crash_rate == 0.5 and m.goal_rate is None
    assert m.conservativeness_mean == pytest.approx(0.25)  # mean of (1, -0.5)
    assert m.conservativeness_std == pytest.approx(0.75)
    assert not math.isnan(m.mse)


def test_safety_and_crash_rate_always_agree():
    gen = torch.Generator().manual_seed(0)
    controls, labels, _ = _runs()
    for _ in range(200):
        barrier = torch.randn(3, 2, 2, generator=gen) + 1.5
        sub = torch.minimum(barrier[1:], torch.randn(2, 2, 2, generator=gen) + 1.5)
        m = closed_loop_metrics(controls, labels, barrier, substep_barrier=sub)
        assert (m.safety >= 0) == (m.crash_rate == 0)
        assert m.safety == pytest.approx(float(torch.cat([barrier, sub]).min()))


def test_crash_rate_counts_nan_as_crash():
    assert crash_rate(torch.tensor([1.0, math.nan, 0.0, 2.0])) == 0.25
    assert crash_rate(torch.tensor([-math.inf, 1.0])) == 0.5


def test_diverged_runs_are_crashes_and_never_safe():
    controls, labels, _ = _runs()
    controls = torch.cat([controls, controls], dim=1)  # N = 4
    barrier = torch.full((3, 4), 2.0)
    sub = torch.full((2, 4), 1.0)
    controls[1, 0, 0] = math.nan  # run 0: the model output NaN
    barrier[2, 1] = math.inf  # run 1: the state went off to infinity (b = +inf)
    sub[0, 2] = math.nan  # run 2: NaN between two steps
    m = closed_loop_metrics(controls, labels, barrier, substep_barrier=sub,
                            reached=torch.tensor([True, True, True, True]))
    assert m.diverged_rate == 0.75
    assert m.crash_rate == 0.75
    assert m.safety == -math.inf and not m.safety >= 0
    assert m.conservativeness_mean == -math.inf
    assert m.goal_rate == 0.25  # a diverged run never counts as having reached its goal
    assert m.to_dict()["diverged_rate"] == 0.75
    # a non-finite state alone also marks the run
    states = torch.zeros(3, 4, 2)
    states[1, 3, 1] = -math.inf
    m2 = closed_loop_metrics(controls[:, 1:2].expand(2, 4, 2).clone(), labels,
                             torch.ones(3, 4), states=states)
    assert m2.diverged_rate == 0.25 and m2.crash_rate == 0.25 and m2.safety == -math.inf


def test_diverged_runs_helper():
    a = torch.zeros(4, 3, 2)
    b = torch.zeros(5, 3)
    a[2, 1, 0] = math.nan
    b[4, 2] = math.inf
    assert diverged_runs(a, None, b).tolist() == [False, True, True]
    with pytest.raises(ValueError, match=r"same number of runs N = 3"):
        diverged_runs(a, torch.zeros(5, 2))
    with pytest.raises(ValueError, match="at least one"):
        diverged_runs(None)


def test_errors_name_argument():
    controls, labels, _ = _runs()
    with pytest.raises(ValueError, match=r"controls must have shape \(T, N, q\)"):
        control_mse(controls[0], labels)
    with pytest.raises(ValueError, match=r"labels must have shape \(T, q\) = \(2, 2\)"):
        control_mse(controls, labels[:1])
    with pytest.raises(TypeError, match="barrier must be a torch.Tensor"):
        min_barrier([1.0])
    with pytest.raises(ValueError, match=r"substep_barrier must hold N = 2 runs"):
        closed_loop_metrics(controls, labels, torch.ones(3, 2), substep_barrier=torch.ones(2, 3))
    with pytest.raises(ValueError, match=r"states must have shape \(T \+ 1, N, n\) with N = 2"):
        closed_loop_metrics(controls, labels, torch.ones(3, 2), states=torch.ones(3, 5, 4))
    with pytest.raises(ValueError, match=r"reached must have shape \(2,\)"):
        closed_loop_metrics(controls, labels, torch.ones(3, 2), reached=torch.ones(3, dtype=bool))


def test_noise_spread_is_the_std_over_the_copies_of_each_scenario():
    """Against numpy, scenario by scenario: runs g * R .. g * R + R - 1 are copies of g."""
    gen = torch.Generator().manual_seed(0)
    t, g, r, q = 5, 3, 4, 2
    controls = torch.randn(t, g * r, q, generator=gen, dtype=torch.float64)
    arr = controls.numpy()
    expected = np.zeros(q)
    for i in range(q):
        per = [[np.std(arr[k, s * r:(s + 1) * r, i]) for s in range(g)] for k in range(t)]
        expected[i] = np.mean(per)
    np.testing.assert_allclose(noise_spread(controls, r).numpy(), expected, rtol=1e-12)
    # copies that do not differ have no noise spread, whatever the spread over scenarios
    scenario = torch.randn(t, g, 1, q, generator=gen, dtype=torch.float64)
    same = scenario.expand(t, g, r, q).reshape(t, g * r, q)
    assert torch.equal(noise_spread(same, r), torch.zeros(q, dtype=torch.float64))
    assert bool((control_uncertainty(same) > 0).all())
    # one copy per scenario: 0; all runs one scenario: the paper's uncertainty
    assert torch.equal(noise_spread(controls, 1), torch.zeros(q, dtype=torch.float64))
    torch.testing.assert_close(noise_spread(controls, g * r), control_uncertainty(controls))


def test_noise_spread_errors():
    controls = torch.zeros(3, 6, 2)
    with pytest.raises(ValueError, match=r"repeats must be a positive int that divides the "
                       r"N = 6 runs of controls \(T, N, q\) = \(3, 6, 2\), got 4"):
        noise_spread(controls, 4)
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="repeats must be a positive int"):
            noise_spread(controls, bad)
    with pytest.raises(ValueError, match=r"controls must have shape \(T, N, q\), got shape "
                       r"\(6, 2\)"):
        noise_spread(torch.zeros(6, 2), 2)
