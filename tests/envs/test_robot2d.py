import math

import pytest
import torch

from abnet.cbf import HOCBF
from abnet.envs import Robot2D, StepInfo, rk4_step

F64 = torch.float64


def test_defaults_match_appendix_b1():
    env = Robot2D()
    x = env.initial_state(3)
    assert x.dtype == F64 and x.shape == (3, 4)
    torch.testing.assert_close(x[0], torch.tensor([5.0, 15.0, 0.0, 2.0], dtype=F64))
    # b = (px - 40)^2 + (py - 15)^2 - 36 at the start
    torch.testing.assert_close(env.barrier(x), torch.full((3, 1), 35.0**2 - 36.0, dtype=F64))
    torch.testing.assert_close(
        env.goal_point(torch.tensor([[-3.0]], dtype=F64)), torch.tensor([[64.0, 12.0]], dtype=F64)
    )
    z = env.observation(x, torch.tensor([[1.5]], dtype=F64))
    assert z.shape == (3, 5) and z[:, 4].eq(1.5).all()


def test_dynamics_are_the_unicycle():
    env = Robot2D()
    x = torch.tensor([[1.0, 2.0, 0.3, 4.0]], dtype=F64)
    u = torch.tensor([[0.7, -1.2]], dtype=F64)
    expected = torch.tensor([[4.0 * math.cos(0.3), 4.0 * math.sin(0.3), 0.7, -1.2]], dtype=F64)
    torch.testing.assert_close(env.dynamics(x, u), expected)


def test_rk4_exact_for_straight_line_acceleration():
    env = Robot2D()
    x = torch.tensor([[0.0, 0.0, 0.0, 2.0]], dtype=F64)
    u = torch.tensor([[0.0, 1.5]], dtype=F64)
    for _ in range(20):
        x, _ = env.step(x, u)
    t = 2.0
    expected = torch.tensor([[2.0 * t + 0.75 * t * t, 0.0, 0.0, 2.0 + 1.5 * t]], dtype=F64)
    torch.testing.assert_close(x, expected, rtol=0, atol=1e-12)


def _turn_error(substeps):
    env = Robot2D()
    v, w, th0 = 3.0, 0.8, 0.2
    x = torch.tensor([[1.0, -1.0, th0, v]], dtype=F64)
    u = torch.tensor([[w, 0.0]], dtype=F64)
    for _ in range(30):
        x, _ = env.step(x, u, substeps=substeps)
    t = 3.0
    exact = torch.tensor(
        [
            1.0 + v / w * (math.sin(th0 + w * t) - math.sin(th0)),
            -1.0 - v / w * (math.cos(th0 + w * t) - math.cos(th0)),
            th0 + w * t,
            v,
        ],
        dtype=F64,
    )
    return float((x[0] - exact).abs().max())


def test_rk4_constant_turn_accuracy_and_fourth_order_convergence():
    e1, e4 = _turn_error(1), _turn_error(4)
    assert e1 < 1e-6
    # global error O(h^4): 4x smaller steps give ~256x smaller error
    assert e4 < e1 / 100


def test_rk4_step_matches_exponential():
    x = torch.tensor([1.0], dtype=F64)
    out = rk4_step(lambda x, u: -x, x, torch.zeros(1, dtype=F64), 0.1)
    # RK4 of x' = -x is the 4th-order Taylor polynomial of exp(-h)
    h = 0.1
    torch.testing.assert_close(
        out, torch.tensor([1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24], dtype=F64)
    )


def test_substep_min_barrier_catches_closest_approach_between_samples():
    env = Robot2D()
    # moves 2 m in +x during the interval, passing (40, 22) at mid-interval
    x = torch.tensor([[39.0, 22.0, 0.0, 20.0]], dtype=F64)
    u = torch.zeros(1, 2, dtype=F64)
    x1, info1 = env.step(x, u, substeps=1)
    x2, info2 = env.step(x, u, substeps=2)
    assert isinstance(info2, StepInfo)
    torch.testing.assert_close(x1, x2)
    torch.testing.assert_close(info1.barrier, torch.tensor([[1.0 + 49.0 - 36.0]], dtype=F64))
    torch.testing.assert_close(info1.min_barrier, info1.barrier)
    torch.testing.assert_close(info2.min_barrier, torch.tensor([[49.0 - 36.0]], dtype=F64))
    assert (info2.min_barrier <= info2.barrier).all()


def test_several_obstacles():
    env = Robot2D(obstacles=[(40.0, 15.0, 6.0), (20.0, 10.0, 2.0), (0.0, 0.0, 1.0)])
    x = torch.tensor([[20.0, 13.0, 0.0, 1.0], [0.5, 0.0, 1.0, 1.0]], dtype=F64)
    b = env.barrier(x)
    expected = torch.tensor(
        [
            [400.0 + 4.0 - 36.0, 9.0 - 4.0, 400.0 + 169.0 - 1.0],
            [39.5**2 + 225.0 - 36.0, 19.5**2 + 100.0 - 4.0, 0.25 - 1.0],
        ],
        dtype=F64,
    )
    torch.testing.assert_close(b, expected)
    cons = env.constraints
    assert [c.name for c in cons] == ["obstacle0", "obstacle1", "obstacle2"]
    for j, c in enumerate(cons):
        torch.testing.assert_close(c(x), b[:, j])
    hocbf = HOCBF(env.system, cons)
    assert hocbf.relative_degrees == (2, 2, 2)
    _, info = env.step(x, torch.zeros(2, 2, dtype=F64), substeps=3)
    assert info.barrier.shape == (2, 3) and info.min_barrier.shape == (2, 3)


def test_hocbf_terms_match_hand_derivation():
    env = Robot2D()
    hocbf = HOCBF(env.system, env.constraints)
    x = torch.tensor([[30.0, 12.0, 0.2, 4.0]], dtype=F64)
    p1 = 0.7
    terms = hocbf.terms(x, torch.tensor([p1], dtype=F64))
    dx, dy, th, v = -10.0, -3.0, 0.2, 4.0
    b = dx * dx + dy * dy - 36.0
    bdot = 2 * dx * v * math.cos(th) + 2 * dy * v * math.sin(th)
    lf = 2 * v * v + p1 * bdot
    lg = [
        2 * v * (dy * math.cos(th) - dx * math.sin(th)),
        2 * (dx * math.cos(th) + dy * math.sin(th)),
    ]
    torch.testing.assert_close(terms.psi, torch.tensor([[bdot + p1 * b]], dtype=F64))
    torch.testing.assert_close(terms.lf, torch.tensor([[lf]], dtype=F64))
    torch.testing.assert_close(terms.lg, torch.tensor([[lg]], dtype=F64))


def test_rollout_shapes_and_float32():
    env = Robot2D(dtype=torch.float32)
    x0 = env.initial_state(4)
    assert x0.dtype == torch.float32
    states, controls, low = env.rollout(x0, lambda x, t: torch.zeros(4, 2), 5, substeps=2)
    assert states.shape == (6, 4, 4) and controls.shape == (5, 4, 2) and low.shape == (5, 4, 1)
    goals = env.sample_goals(7, generator=torch.Generator().manual_seed(0))
    assert goals.shape == (7, 1) and bool(((goals >= -10) & (goals <= 10)).all())
    torch.testing.assert_close(env.goal_grid(3)[:, 0], torch.tensor([-10.0, 0.0, 10.0]))


def test_errors():
    env = Robot2D()
    x = env.initial_state(2)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 4\)"):
        env.step(torch.zeros(2, 3, dtype=F64), torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 2\)"):
        env.step(x, torch.zeros(2, 3, dtype=F64))
    with pytest.raises(TypeError, match="x must be a floating-point tensor"):
        env.barrier([[1.0, 2.0, 3.0, 4.0]])
    with pytest.raises(ValueError, match="substeps must be a positive int, received 0"):
        env.step(x, torch.zeros(2, 2, dtype=F64), substeps=0)
    with pytest.raises(ValueError, match="obstacle radii must be positive"):
        Robot2D(obstacles=[(1.0, 2.0, -1.0)])
    with pytest.raises(ValueError, match=r"\(x, y, R\) triples"):
        Robot2D(obstacles=[(1.0, 2.0)])
    with pytest.raises(ValueError, match="dt must be a positive float"):
        Robot2D(dt=0.0)
    with pytest.raises(ValueError, match="n must be a positive int"):
        env.initial_state(0)
    with pytest.raises(ValueError, match=r"goal must have shape \(\.\.\., 1\)"):
        env.observation(x, torch.zeros(2, 2, dtype=F64))
