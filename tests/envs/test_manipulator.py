import math

import pytest
import torch

from abnet.cbf import HOCBF
from abnet.envs import Manipulator

F64 = torch.float64


def test_end_effector_and_barrier_formula():
    env = Manipulator()
    x = torch.tensor([[0.3, 0.0, 1.2, 0.0], [math.pi / 2, 1.0, math.pi / 2, -1.0]], dtype=F64)
    p = env.end_effector(x)
    px = 3 * math.cos(0.3) + 3 * math.cos(1.2)
    py = 3 * math.sin(0.3) + 3 * math.sin(1.2)
    torch.testing.assert_close(p[0], torch.tensor([px, py], dtype=F64))
    torch.testing.assert_close(p[1], torch.tensor([0.0, 6.0], dtype=F64), atol=1e-12, rtol=0)
    # b = (l1 c1 + l2 c2 - x0)^2 + (l1 s1 + l2 s2 - y0)^2 - R^2 with (x0, y0, R) = (0, 7, 4)
    expected = torch.tensor([[px**2 + (py - 7) ** 2 - 16], [1.0 - 16.0]], dtype=F64)
    torch.testing.assert_close(env.barrier(x), expected)


def test_double_integrator_rk4_exact():
    env = Manipulator()
    x = torch.tensor([[0.1, 0.5, -0.2, -0.3]], dtype=F64)
    u = torch.tensor([[0.4, -1.0]], dtype=F64)
    for _ in range(15):
        x, _ = env.step(x, u)
    t = 1.5
    expected = torch.tensor(
        [[0.1 + 0.5 * t + 0.2 * t * t, 0.5 + 0.4 * t, -0.2 - 0.3 * t - 0.5 * t * t, -0.3 - t]],
        dtype=F64,
    )
    torch.testing.assert_close(x, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("elbow", [1, -1])
def test_inverse_kinematics_round_trip(elbow):
    env = Manipulator(elbow=elbow)
    gen = torch.Generator().manual_seed(1)
    goals = torch.cat([env.sample_goals(20, generator=gen), torch.tensor([[4.25, 1.5]], dtype=F64)])
    angles = env.inverse_kinematics(goals)
    x = torch.stack([angles[:, 0], 0 * angles[:, 0], angles[:, 1], 0 * angles[:, 0]], -1)
    torch.testing.assert_close(env.end_effector(x), goals, rtol=0, atol=1e-10)
    assert bool((elbow * (angles[:, 1] - angles[:, 0]) >= 0).all())


def test_default_task_puts_the_obstacle_in_the_way():
    env = Manipulator()
    x0 = env.initial_state(5, generator=torch.Generator().manual_seed(0))
    p0 = env.end_effector(x0)
    assert bool((p0[:, 0] >= 3.5).all() and (p0[:, 0] <= 5.0).all())
    assert bool((x0[:, [1, 3]] == 0).all())
    goals = env.goal_grid(9)
    assert bool((env.barrier(x0) > 0).all())
    # straight joint-space interpolation from start to goal IK crosses the obstacle
    target = env.inverse_kinematics(goals)
    s = torch.linspace(0, 1, 101, dtype=F64).view(-1, 1, 1)
    path = x0[0, [0, 2]] + s * (target - x0[0, [0, 2]])
    xs = torch.stack([path[..., 0], 0 * path[..., 0], path[..., 1], 0 * path[..., 0]], -1)
    assert bool((env.barrier(xs).amin(0) < 0).all())


def test_several_obstacles_and_hocbf():
    env = Manipulator(obstacles=[(0.0, 7.0, 4.0), (-4.0, -3.0, 1.0)])
    x = env.initial_state(3)
    b = env.barrier(x)
    assert b.shape == (3, 2)
    for j, c in enumerate(env.constraints):
        torch.testing.assert_close(c(x), b[:, j])
    assert HOCBF(env.system, env.constraints).relative_degrees == (2, 2)


def test_initial_state_determinism():
    env = Manipulator()
    a = env.initial_state(4, generator=torch.Generator().manual_seed(7))
    b = env.initial_state(4, generator=torch.Generator().manual_seed(7))
    c = env.initial_state(4, generator=torch.Generator().manual_seed(8))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)
    fixed = env.initial_state(2)
    torch.testing.assert_close(env.end_effector(fixed)[1], torch.tensor([4.25, 1.25], dtype=F64))
    z = env.observation(fixed, torch.tensor([[-4.0, 1.0]], dtype=F64))
    assert z.shape == (2, 6) and z[:, 4:].tolist() == [[-4.0, 1.0], [-4.0, 1.0]]


def test_errors():
    with pytest.raises(ValueError, match="goal_box .* is not inside the reachable annulus"):
        Manipulator(goal_box=((-7.0, -6.5), (0.0, 1.0)))
    with pytest.raises(ValueError, match="elbow must be 1 or -1, received 0"):
        Manipulator(elbow=0)
    with pytest.raises(ValueError, match="l1 and l2 must be positive"):
        Manipulator(l1=0.0)
    with pytest.raises(ValueError, match="start_box must have low <= high"):
        Manipulator(start_box=((5.0, 3.5), (0.5, 2.5)))
    env = Manipulator()
    with pytest.raises(ValueError, match=r"goal must have shape \(\.\.\., 2\)"):
        env.goal_distance(env.initial_state(1), torch.zeros(1, 1, dtype=F64))
