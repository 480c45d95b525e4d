"""Why robot models were safe but did not do their job: three measurements.

    python benchmarks/robot_competence.py            # all three (about 2 min on 2 cores)
    python benchmarks/robot_competence.py speed      # one of: speed, horizon, experts

speed    2D robot: an E2E MLP and a BNet trained on the expert's own trajectories
         (explore 0) and on noise-injected runs (explore 0.1, the default): the spread of
         the runs' speeds over their first 30 steps (0: every run has the same speed
         profile, so speed is a function of position in the data), the learned speed
         feedback du2/dv on the training states (the expert's is -0.5 off the obstacle),
         and the closed-loop top speed, goal and crash rates from the fixed start.
horizon  2D robot: how close the expert's own test trajectory gets to its goal within its
         labels, i.e. why the goal test runs past the label horizon (``overtime``).
experts  manipulator, the authors' start / goal regions: goal rate and min b of the
         HOCBF-QP expert with the joint-space and the task-space nominal controllers.
"""

from __future__ import annotations

import sys
import time

import torch

from abnet.data import select_test_trajectory
from abnet.envs import Manipulator, Robot2D
from abnet.eval import InputNoise, evaluate
from abnet.experts import (
    CBFQPExpert,
    JointGoalController,
    TaskSpaceGoalController,
    generate_dataset,
)
from abnet.train import train


def speed() -> None:
    env = Robot2D()
    test = select_test_trajectory(generate_dataset(env, n_trajectories=3, seed=1000))
    print("speed feedback (2D robot, 50 trajectories, 10 epochs, seed 0)")
    print(f"{'data':<12} {'model':<5} {'v spread':>8} {'du2/dv':>7} {'v max':>6} "
          f"{'goal':>5} {'crash':>5}")
    for explore in (0.0, 0.1):
        data = generate_dataset(env, n_trajectories=50, seed=0, explore=explore)
        spread = float(data.states[:, 3].reshape(50, -1)[:, :30].std(dim=0).mean())
        for model in ("e2e", "bnet"):
            trained = train("robot2d", model, data=data, epochs=10, seed=0, progress=False)
            policy, stats = trained.policy, trained.stats
            x = data.states[::7]
            z = data.inputs[::7]

            def u_at(dv: float, x=x, z=z, policy=policy, stats=stats) -> torch.Tensor:
                xs, zs = x.clone(), z.clone()
                xs[:, 3] += dv
                zs[:, 3] += dv
                with torch.no_grad():
                    return policy(xs.float(), stats.normalize(zs).float())

            slope = float(((u_at(1.0) - u_at(-1.0)) / 2)[:, 1].mean())
            res = evaluate(policy, env, test, stats, runs=100, noise=InputNoise(0.1),
                           goal_tol=2.0, overtime=0.5)
            print(f"explore {explore:<4} {model:<5} {spread:>8.3f} {slope:>7.3f} "
                  f"{float(res.states[..., 3].max()):>6.1f} {res.metrics.goal_rate:>5.0%} "
                  f"{res.metrics.crash_rate:>5.0%}")


def horizon() -> None:
    env = Robot2D()
    data = generate_dataset(env, n_trajectories=3, seed=1000)
    test = select_test_trajectory(data)
    dist = env.goal_distance(test.states, test.goal.expand(len(test.states), -1))
    print(f"expert test trajectory: {len(test.labels)} labels, goal {test.goal.tolist()}; "
          f"distance to the goal at the last label {float(dist[-1]):.2f} m, closest "
          f"{float(dist.min()):.2f} m (goal tolerance 2 m)")


def experts() -> None:
    env = Manipulator()
    print("manipulator expert, authors' start / goal regions, 200 runs x 350 steps, seed 0")
    for nominal in (JointGoalController(), TaskSpaceGoalController()):
        t0 = time.perf_counter()
        _, roll = generate_dataset(env, CBFQPExpert(env, nominal=nominal), n_trajectories=200,
                                   seed=0, return_rollout=True)
        dist = env.goal_distance(roll.states, roll.goals.unsqueeze(0))
        reached = dist.amin(0) < 0.2
        first = (dist < 0.2).double().argmax(0)[reached]
        print(f"  {type(nominal).__name__:<24} goal {float(reached.double().mean()):.0%}, "
              f"min b {float(roll.min_barrier.min()):+.4f}, median steps to the goal "
              f"{float(first.double().median()):.0f}, max |u| "
              f"{float(roll.controls.abs().max()):.2f} ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    torch.set_num_threads(1)
    which = sys.argv[1:] or ["horizon", "experts", "speed"]
    for name in which:
        {"speed": speed, "horizon": horizon, "experts": experts}[name]()
