import pytest
import torch

from abnet.envs import Manipulator, Robot2D
from abnet.experts import (
    CBFQPExpert,
    JointGoalController,
    TaskSpaceGoalController,
    UnicycleGoalController,
    generate_dataset,
)

F64 = torch.float64


@pytest.fixture(scope="module")
def robot_run():
    env = Robot2D()
    data, roll = generate_dataset(
        env, n_trajectories=12, steps=160, seed=0, substeps=4, return_rollout=True
    )
    return env, data, roll


@pytest.fixture(scope="module")
def manipulator_run():
    env = Manipulator()
    data, roll = generate_dataset(
        env, n_trajectories=30, steps=300, seed=1, substeps=4, return_rollout=True
    )
    return env, data, roll


def test_robot_expert_is_safe_between_samples_and_reaches_the_goal(robot_run):
    env, data, roll = robot_run
    assert float(roll.min_barrier.min()) >= -1e-6
    assert float(roll.margin.min()) >= -1e-8
    assert bool(roll.active.any())  # the obstacle mattered
    dist = torch.stack([env.goal_distance(s, roll.goals) for s in roll.states])
    assert float(dist.amin(0).max()) < 1.0  # every run passes within 1 m of its destination
    assert data.metadata["min_barrier"] == pytest.approx(float(roll.min_barrier.min()))


def test_robot_dataset_layout(robot_run):
    env, data, roll = robot_run
    assert len(data) == 12 * 160 and data.num_trajectories == 12
    assert data.inputs.shape == (1920, 5) and data.labels.shape == (1920, 2)
    assert data.metadata["env"] == "robot2d" and data.metadata["goal_columns"] == [4]
    traj = data.trajectory(3)
    torch.testing.assert_close(traj.states, roll.states[:-1, 3])
    torch.testing.assert_close(traj.labels, roll.controls[:, 3])
    torch.testing.assert_close(traj.inputs[:, 4], roll.goals[3].expand(160))
    torch.testing.assert_close(traj.states[0], torch.tensor([5.0, 15.0, 0.0, 2.0], dtype=F64))
    assert bool((roll.goals.abs() <= 10).all())


def test_manipulator_expert_is_safe_and_reaches_the_goal(manipulator_run):
    env, data, roll = manipulator_run
    assert float(roll.min_barrier.min()) >= -1e-6
    assert bool(roll.active.any())
    final = env.goal_distance(roll.states[-1], roll.goals)
    assert float(final.max()) < 0.2
    assert data.inputs.shape == (30 * 300, 6)
    assert data.metadata["goal_columns"] == [4, 5]


@pytest.mark.parametrize("make", [Robot2D, Manipulator])
def test_nominal_alone_collides(make):
    # the same runs without the HOCBF filter hit the obstacle: the expert's safety is not free
    env = make()
    nominal = UnicycleGoalController() if make is Robot2D else JointGoalController()
    gen = torch.Generator().manual_seed(0)
    goals = env.sample_goals(8, generator=gen)
    if make is Robot2D:
        goals = goals * 0.1  # near head-on destinations
    x0 = env.initial_state(8, generator=gen)
    _, _, low = env.rollout(x0, lambda x, t: nominal(env, x, goals), 150, substeps=2)
    assert float(low.min()) < 0


def test_single_constraint_solution_matches_closed_form():
    env = Robot2D()
    expert = CBFQPExpert(env)
    gen = torch.Generator().manual_seed(3)
    x = torch.stack(
        [
            20 + 15 * torch.rand(64, generator=gen, dtype=F64),
            8 + 14 * torch.rand(64, generator=gen, dtype=F64),
            0.6 * torch.rand(64, generator=gen, dtype=F64) - 0.3,
            2 + 3 * torch.rand(64, generator=gen, dtype=F64),
        ],
        -1,
    )
    goal = 4 * torch.rand(64, 1, generator=gen, dtype=F64) - 2
    u, info = expert(x, goal, return_info=True)
    # one half-space: u = u_ref + max(0, -margin(u_ref)) lg / |lg|^2 (projection with W = I)
    terms = expert.hocbf.terms(x, torch.tensor([1.0], dtype=F64))
    m_ref = terms.margin(info.u_ref, torch.tensor([1.0], dtype=F64))[:, 0]
    lg = terms.lg[:, 0]
    expected = info.u_ref + (torch.clamp(-m_ref, min=0) / (lg * lg).sum(-1)).unsqueeze(-1) * lg
    torch.testing.assert_close(u, expected, rtol=1e-9, atol=1e-9)
    assert bool(info.active[:, 0].eq(m_ref < 0).all())
    assert bool((m_ref < 0).any() and (m_ref > 0).any())


def test_weights_and_several_obstacles():
    env = Robot2D(obstacles=[(40.0, 15.0, 6.0), (25.0, 9.0, 2.0), (30.0, 21.0, 2.0)])
    expert = CBFQPExpert(env, weights=[1.0, 4.0])
    data, roll = generate_dataset(env, expert, n_trajectories=6, steps=120, return_rollout=True)
    assert roll.min_barrier.shape == (120, 6, 3)
    assert float(roll.min_barrier.min()) >= -1e-6
    assert data.metadata["expert_settings"]["weights"] == [1.0, 4.0]


def test_seeded_generation_is_deterministic():
    env = Manipulator()
    a = generate_dataset(env, n_trajectories=3, steps=20, seed=5)
    b = generate_dataset(env, n_trajectories=3, steps=20, seed=5)
    c = generate_dataset(env, n_trajectories=3, steps=20, seed=6)
    torch.testing.assert_close(a.labels, b.labels)
    torch.testing.assert_close(a.inputs, b.inputs)
    assert not torch.allclose(a.inputs, c.inputs)


def test_errors():
    env = Robot2D()
    with pytest.raises(ValueError, match=r"penalties must have shape \(2,\) or \(1, 2\)"):
        CBFQPExpert(env, penalties=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="penalties must be finite and >= 0"):
        CBFQPExpert(env, penalties=[1.0, -1.0])
    with pytest.raises(ValueError, match="weights must be 2 positive values"):
        CBFQPExpert(env, weights=[1.0, 0.0])
    with pytest.raises(TypeError, match="UnicycleGoalController needs a Robot2D env"):
        CBFQPExpert(Manipulator(), nominal=UnicycleGoalController())(
            Manipulator().initial_state(1), torch.zeros(1, 2, dtype=F64)
        )
    with pytest.raises(ValueError, match=r"goals must have shape \(3, 1\)"):
        generate_dataset(env, n_trajectories=3, steps=2, goals=torch.zeros(2, 1, dtype=F64))
    with pytest.raises(ValueError, match="expert must be a CBFQPExpert built for the same env"):
        generate_dataset(env, CBFQPExpert(Robot2D()), n_trajectories=1, steps=1)
    with pytest.raises(ValueError, match=r"x0 must have shape \(2, 4\)"):
        generate_dataset(env, n_trajectories=2, steps=1, x0=env.initial_state(3))
    with pytest.raises(ValueError, match="steps must be a positive int"):
        generate_dataset(env, n_trajectories=1, steps=0)


def test_exact_head_on_goal_stays_safe_but_deadlocks():
    # documented limitation: with dst = 0 the steering has no leverage (L_g b_u1 = 0 by
    # symmetry), so the filtered controller brakes to a stop in front of the obstacle
    env = Robot2D()
    _, roll = generate_dataset(
        env, goals=torch.zeros(1, 1, dtype=F64), steps=137, return_rollout=True
    )
    assert float(roll.min_barrier.min()) >= 0
    assert float(roll.states[-1, 0, 3]) < 0.5 and float(roll.states[-1, 0, 0]) < 34.0
    assert float(roll.controls[:, 0, 0].abs().max()) < 1e-9


@pytest.mark.parametrize("make", [Robot2D, Manipulator])
def test_exploration_keeps_expert_labels_at_the_visited_states(make):
    env = make()
    plain = generate_dataset(env, n_trajectories=4, steps=60, seed=3)
    data, roll = generate_dataset(env, n_trajectories=4, steps=60, seed=3, explore=0.2,
                                  return_rollout=True)
    expert = CBFQPExpert(env)
    goals = roll.goals.repeat_interleave(60, dim=0)
    # every label is the unperturbed expert's control at the state the run visited ...
    torch.testing.assert_close(data.labels, expert(data.states, goals), rtol=0, atol=1e-12)
    # ... while the runs themselves left the expert's path, and stayed safe
    assert float((data.states - plain.states).abs().max()) > 0.1
    assert float(roll.min_barrier.min()) >= -1e-6
    assert data.metadata["explore"] == 0.2 and plain.metadata["explore"] == 0.0
    if make is Robot2D:
        # the runs' speeds before the obstacle: one profile for every expert run (so the
        # speed is a function of the position in the data), a spread once they explore
        def spread(d):
            return float(d.states[:, 3].reshape(4, 60)[:, :30].std(dim=0).mean())

        assert spread(plain) < 1e-9 and spread(data) > 0.05


@pytest.mark.parametrize("explore", [-0.1, float("nan"), float("inf"), True])
def test_exploration_must_be_finite_and_non_negative(explore):
    with pytest.raises(ValueError, match="explore must be a finite number >= 0"):
        generate_dataset(Robot2D(), n_trajectories=1, steps=1, explore=explore)


def test_task_space_controller_tracks_the_end_effector_pd_law():
    # with no damping and a bent arm, the joint accelerations must give the end effector
    # exactly p'' = k_p (p* - p) - k_d p'; p'' is computed here from autograd derivatives of
    # the env's forward kinematics, independently of the controller's Jacobian formulas
    env = Manipulator()
    ctrl = TaskSpaceGoalController(damping=0.0)
    gen = torch.Generator().manual_seed(0)
    x = torch.stack([torch.rand(5, generator=gen, dtype=F64) * 2 + 0.3,
                     torch.randn(5, generator=gen, dtype=F64),
                     torch.rand(5, generator=gen, dtype=F64) + 2.6,
                     torch.randn(5, generator=gen, dtype=F64)], -1)
    goal = env.sample_goals(5, generator=gen)
    u = ctrl(env, x, goal)

    def p_of(theta):
        s = torch.stack([theta[0], theta.new_zeros(()), theta[1], theta.new_zeros(())])
        return env.end_effector(s)

    for k in range(5):
        theta, omega = x[k, [0, 2]], x[k, [1, 3]]
        jac = torch.autograd.functional.jacobian(p_of, theta)
        hess = torch.autograd.functional.hessian(lambda t: p_of(t)[0], theta), \
            torch.autograd.functional.hessian(lambda t: p_of(t)[1], theta)
        p_ddot = jac @ u[k] + torch.stack([omega @ h @ omega for h in hess])
        wanted = 0.25 * (goal[k] - p_of(theta)) - 1.0 * (jac @ omega)
        torch.testing.assert_close(p_ddot, wanted, rtol=0, atol=1e-10)
    at_goal = env.initial_state(3)
    u0 = ctrl(env, at_goal, env.end_effector(at_goal))
    torch.testing.assert_close(u0, torch.zeros_like(u0), rtol=0, atol=1e-12)


def test_manipulator_default_expert_reaches_goals_the_joint_pd_deadlocks_on():
    # from the authors' start region, the joint-space PD swings the arm over the top into
    # the obstacle and some runs end pressed against it; the task-space nominal goes under
    env = Manipulator()
    gen = torch.Generator().manual_seed(0)
    goals = torch.tensor([[4.13, 3.49], [4.76, 3.0], [3.42, 4.08]], dtype=F64)
    x0 = env.initial_state(3, generator=gen)
    reach = {}
    for nominal in (JointGoalController(), TaskSpaceGoalController()):
        _, roll = generate_dataset(env, CBFQPExpert(env, nominal=nominal), goals=goals, x0=x0,
                                   steps=350, return_rollout=True)
        assert float(roll.min_barrier.min()) >= -0.05
        reach[type(nominal).__name__] = env.goal_distance(roll.states[-1], goals)
    assert float(reach["TaskSpaceGoalController"].max()) < 0.05
    assert float(reach["JointGoalController"].max()) > 1.0
