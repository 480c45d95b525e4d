import math

import pytest
import torch

from abnet.eval._metrics import (
    closed_loop_metrics,
    control_mse,
    control_uncertainty,
    crash_rate,
    min_barrier,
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
    assert m.safety == pytest.approx(-1.0)
    assert m.conservativeness_mean == pytest.approx(0.5)
    assert m.conservativeness_std == pytest.approx(1.5)
    assert m.uncertainty == pytest.approx((0.5, 1.5))
    assert m.crash_rate == pytest.approx(0.5)
    assert m.goal_rate == pytest.approx(0.5)
    d = m.to_dict()
    assert d["u1_uncertainty"] == pytest.approx(0.5) and d["u2_uncertainty"] == pytest.approx(1.5)
    assert "uncertainty" not in d and d["runs"] == 2


def test_crash_between_steps_counts_only_in_crash_rate():
    controls, labels, _ = _runs()
    barrier = torch.ones(3, 2)
    sub = torch.tensor([[1.0, -0.5], [1.0, 1.0]])
    m = closed_loop_metrics(controls, labels, barrier, substep_barrier=sub)
    assert m.safety == 1.0 and m.crash_rate == 0.5 and m.goal_rate is None
    assert not math.isnan(m.mse)


def test_errors_name_argument():
    controls, labels, _ = _runs()
    with pytest.raises(ValueError, match=r"controls must have shape \(T, N, q\)"):
        control_mse(controls[0], labels)
    with pytest.raises(ValueError, match=r"labels must have shape \(T, q\) = \(2, 2\)"):
        control_mse(controls, labels[:1])
    with pytest.raises(TypeError, match="barrier must be a torch.Tensor"):
        min_barrier([1.0])
    with pytest.raises(ValueError, match=r"reached must have shape \(2,\)"):
        closed_loop_metrics(controls, labels, torch.ones(3, 2), reached=torch.ones(3, dtype=bool))
