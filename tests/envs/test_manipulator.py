import math

import pytest
import torch

from abnet.cbf import HOCBF
from abnet.envs import Manipulator
from abnet.envs.manipulator import AUTHORS_LAYOUT, MIRRORED_LAYOUT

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


@pytest.mark.parametrize("layout", ["authors", "mirrored"])
def test_layouts_put_the_obstacle_in_the_way(layout):
    env = Manipulator(**(AUTHORS_LAYOUT if layout == "authors" else MIRRORED_LAYOUT))
    lo_x, hi_x = env.start_box[0]
    x0 = env.initial_state(5, generator=torch.Generator().manual_seed(0))
    p0 = env.end_effector(x0)
    assert bool((p0[:, 0] >= lo_x).all() and (p0[:, 0] <= hi_x).all())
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


def test_authors_layout_is_the_default_and_matches_their_trajectories():
    # the authors' 49 validation runs: start angles θ1 in [1.63, 3.06], θ2 in [1.68, 3.13]
    # with the end effector in x [-5.98, -3.17], y [0.39, 4.88]; goals x [1.25, 5.58],
    # y [1.01, 4.17]
    env = Manipulator()
    assert env.start_box == AUTHORS_LAYOUT["start_box"]
    gen = torch.Generator().manual_seed(0)
    x0 = env.initial_state(500, generator=gen)
    for col, (lo, hi) in zip((0, 2), AUTHORS_LAYOUT["start_angles"], strict=True):
        assert float(x0[:, col].min()) >= lo and float(x0[:, col].max()) <= hi
        assert float(x0[:, col].max() - x0[:, col].min()) > 0.8 * (hi - lo)
    p0 = env.end_effector(x0)
    (x_lo, x_hi), (y_lo, y_hi) = AUTHORS_LAYOUT["start_box"]
    assert float(p0[:, 0].min()) >= x_lo and float(p0[:, 0].max()) <= x_hi
    assert float(p0[:, 1].min()) >= y_lo and float(p0[:, 1].max()) <= y_hi
    assert bool((env.barrier(x0) > 0).all()) and bool((x0[:, [1, 3]] == 0).all())
    goals = torch.cat([env.sample_goals(500, generator=gen), env.goal_grid(30)])
    (x_lo, x_hi), (y_lo, y_hi) = AUTHORS_LAYOUT["goal_box"]
    assert float(goals[:, 0].min()) >= x_lo and float(goals[:, 0].max()) <= x_hi
    assert float(goals[:, 1].min()) >= y_lo and float(goals[:, 1].max()) <= y_hi
    # the box reaches past the arm's reach (6) and is cut to it
    assert float(torch.linalg.vector_norm(goals, dim=-1).max()) <= 6.0 - 0.05
    fixed = env.initial_state(3)
    torch.testing.assert_close(fixed[0], fixed[2])
    assert bool(env._start_point_ok(env.end_effector(fixed)).all())


def test_initial_state_determinism():
    env = Manipulator(**MIRRORED_LAYOUT)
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
    with pytest.raises(ValueError, match="goal_box .* has no point inside the reachable annulus"):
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
