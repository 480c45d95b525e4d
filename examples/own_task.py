"""A task of your own: a point mass that must stop before a wall (docs/your_own_task.md)."""
import torch

from abnet.cbf import SafetyConstraint
from abnet.data import select_test_trajectory
from abnet.envs import ObstacleGoalEnv
from abnet.eval import InputNoise, evaluate
from abnet.experts import CBFQPExpert
from abnet.tasks import Task, register_task
from abnet.train import generate_data, train


class WallStop(ObstacleGoalEnv):  # state (px, py, vx, vy), control (ax, ay), goal (gx, gy)
    name, state_dim, control_dim, goal_dim, obs_dim, u_max = "wall-stop", 4, 2, 2, 6, (6.0, 6.0)
    wall = 10.0  # the mass must keep px <= wall

    def __init__(self):
        super().__init__(dt=0.1)
        self._constraints = [SafetyConstraint(lambda x: self.wall - x[..., 0], name="wall")]

    def drift(self, x):  # f(x) = (vx, vy, 0, 0)
        return torch.cat([x[..., 2:], torch.zeros_like(x[..., 2:])], -1)

    def input_matrix(self, x):  # g(x) = [0; I]
        return torch.eye(4, dtype=x.dtype)[:, 2:].expand(*x.shape[:-1], 4, 2)

    def barrier(self, x):  # b(x) = wall - px >= 0, relative degree 2
        return self.wall - x[..., :1]

    def initial_state(self, n=1, *, generator=None):
        return torch.zeros(n, 4, dtype=self.dtype)

    def sample_goals(self, n, *, generator=None):  # up to 0.2 m before the wall
        r = torch.rand(n, 2, generator=generator, dtype=self.dtype)
        return torch.stack([7.0 + 2.8 * r[:, 0], 6.0 * r[:, 1] - 3.0], -1)

    def goal_distance(self, x, goal):
        return torch.linalg.vector_norm(x[..., :2] - goal, dim=-1)


def pd_toward_goal(env, x, goal):  # underdamped: alone, it overshoots into the wall
    return (2.0 * (goal - x[..., :2]) - x[..., 2:]).clamp(-6.0, 6.0)


TASK = register_task(Task("wall-stop", WallStop, hidden=(64, 32), goal_tol=0.5, steps=80,
                          expert=lambda env: CBFQPExpert(env, nominal=pd_toward_goal)))


def main(epochs=10, trajectories=40, runs=50, models=("bnet", "abnet")):
    test = select_test_trajectory(generate_data(TASK, n_trajectories=3, seed=1000))
    for model in models:
        trained = train(TASK, model, generate_trajectories=trajectories, epochs=epochs)
        m = evaluate(trained.policy, WallStop(), test, trained.stats, runs=runs,
                     noise=InputNoise(0.1), goal_tol=TASK.goal_tol, overtime=0.5).metrics
        print(f"{model}: crash {m.crash_rate:.0%}, goal {m.goal_rate:.0%}, min b {m.safety:.3f}")
        yield model, trained, m


if __name__ == "__main__":
    list(main())
