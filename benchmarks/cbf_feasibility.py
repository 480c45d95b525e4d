"""Where the robots' HOCBF QPs with the env's control bounds are infeasible inside the safe set.

Usage::

    .venv/bin/python benchmarks/cbf_feasibility.py [--samples 20000] [--seed 0]

For the 2D robot and the manipulator it builds the HOCBF of the task (``Task.hocbf(env,
bounds=True)``: the env's constraints, linear class-K, the env's action box as control
bounds), samples states uniformly from a box of the state space, and prints, for equal
penalties p_1 = p_2 = p (the expert's p = 1 and the ends of the models' range (0, 4)), the
fraction of states inside the safe set (b >= 0 and ψ_1 >= 0) where the QP has no solution,
and the worst such state. The models' own QPs have no control bounds (the default of
``Task.hocbf``), where only a vanishing ``L_g ψ_1`` can make a row infeasible.
"""

from __future__ import annotations

import argparse
import math

import torch

from abnet.cbf import check_feasibility
from abnet.tasks import get_task

# State boxes (task, low, high): the robot's workspace at speeds up to 8 m/s (the expert
# cruises at 5); the manipulator's joint angles and rates up to 1 rad/s.
# A second robot box holds only the 20 m x 20 m square around the obstacle (40, 15, R = 6).
BOXES = (
    ("robot2d", (0.0, 0.0, -math.pi, 0.0), (70.0, 30.0, math.pi, 8.0)),
    ("robot2d", (30.0, 5.0, -math.pi, 0.0), (50.0, 25.0, math.pi, 8.0)),
    ("manipulator", (-math.pi, -1.0, -math.pi, -1.0), (math.pi, 1.0, math.pi, 1.0)),
)
PENALTIES = (0.25, 1.0, 4.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print("| task | box | p_1 = p_2 | inside | infeasible inside | fraction | worst state |")
    print("|---|---|---|---|---|---|---|")
    for name, low, high in BOXES:
        task = get_task(name)
        env = task.make_env()
        hocbf = task.hocbf(env, bounds=True)
        lo = torch.tensor(low, dtype=torch.float64)
        hi = torch.tensor(high, dtype=torch.float64)
        gen = torch.Generator().manual_seed(args.seed)
        x = lo + (hi - lo) * torch.rand(args.samples, lo.numel(), generator=gen,
                                        dtype=torch.float64)
        box = " x ".join(f"[{a:.3g}, {b:.3g}]" for a, b in zip(low, high, strict=True))
        for p in PENALTIES:
            frac, info = check_feasibility(hocbf, x, lower=p, top=p, worst=1)
            worst = ("-" if info.worst.shape[0] == 0 else
                     "(" + ", ".join(f"{v:.2f}" for v in info.worst[0].tolist()) + ")")
            print(f"| {name} | {box} | {p:g} | {info.num_inside} | {info.num_infeasible} | "
                  f"{frac.item():.2%} | {worst} |")


if __name__ == "__main__":
    main()
