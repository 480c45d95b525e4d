"""What the paper's full manipulator table costs on this machine, from timed training steps.

``abnet reproduce manipulator`` at its full defaults trains the nine models of Table 2 on 1000
expert trajectories of 350 steps (350,000 samples) for 10 epochs. This script times one
training step (forward, loss, backward, Adam) of every registry model at the manipulator's
shapes (observation 6, hidden (128, 256, 128, 128, 32, 32), the task's HOCBF), and, beside
it, the step of the same model's stacked MLP alone (``abnet.nn.StackedMLP`` with the model's
number of trained networks: the arithmetic every model must do whatever the rest costs).
Steps of all models are interleaved, medians over repeats, 1 torch thread. The totals
extrapolate the steps to the full plan: ``steps per epoch x epochs x seconds per step``
(``--batch 128`` is the full plan's, the authors' manipulator batch).

The target of the deployment issue is <= 90 min for the whole command on 2 cores; with two
models training at a time (one per core), its training alone needs at least
``sum / 2`` of the per-model times below (and no single model may exceed 90 min).

Run:  .venv/bin/python benchmarks/manipulator_scale.py [--batch 64] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from abnet.models import build_policy
from abnet.nn import StackedMLP
from abnet.tasks import TABLE_ROWS, get_task

SAMPLES, EPOCHS = 1000 * 350, 10  # the full plan: 1000 trajectories x 350 steps, 10 epochs
TRAINED = {"e2e-mcd": 1}  # networks trained, where it differs from the table's heads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=128,
                        help="mini-batch (the full plan's: 128; abnet train's default: 64)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    task = get_task("manipulator")
    env = task.make_env()
    hocbf = task.hocbf(env)
    n_in = env.obs_dim
    gen = torch.Generator().manual_seed(0)
    x = env.initial_state(args.batch, generator=gen).to(torch.float32)
    z = torch.randn(args.batch, n_in, generator=gen)
    u = torch.randn(args.batch, env.control_dim, generator=gen)

    steps = {}
    for label, name, heads in TABLE_ROWS:
        policy = build_policy(name, hocbf, n_in, hidden=task.hidden, heads=heads).float()
        opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
        # the networks it trains: E2Es-MCD trains one (its heads are dropout samples at test time)
        mlp = StackedMLP(n_in, task.hidden, env.control_dim + 1, heads=TRAINED.get(name, heads))
        opt_mlp = torch.optim.Adam(mlp.parameters(), lr=1e-3)

        def step(policy=policy, opt=opt):
            opt.zero_grad()
            policy.loss(x, z, u).backward()
            opt.step()

        def step_mlp(mlp=mlp, opt=opt_mlp):
            opt.zero_grad()
            mlp(z).square().mean().backward()
            opt.step()

        steps[label] = (step, step_mlp)
    times = {label: ([], []) for label in steps}
    for fns in steps.values():  # warm-up
        for fn in fns:
            fn()
            fn()
    for _ in range(args.repeats):
        for label, fns in steps.items():
            for fn, out in zip(fns, times[label], strict=True):
                start = time.perf_counter()
                fn()
                out.append(time.perf_counter() - start)

    per_epoch = -(-SAMPLES // args.batch)
    print(f"# Full manipulator plan from timed steps (batch {args.batch}, {per_epoch} steps per "
          f"epoch, {EPOCHS} epochs, 1 thread)\n")
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, torch {torch.__version__}, "
          f"{platform.processor() or platform.machine()}, median of {args.repeats} interleaved "
          f"repeats; load average at the end {os.getloadavg()[0]:.2f}\n")
    print("| model | heads | step [ms] | MLP alone [ms] | full plan [min] "
          "| MLP alone, full plan [min] |")
    print("|---|---|---|---|---|---|")
    total = total_mlp = 0.0
    for label, _, heads in TABLE_ROWS:
        step_s, mlp_s = (statistics.median(v) for v in times[label])
        minutes = per_epoch * EPOCHS * step_s / 60
        minutes_mlp = per_epoch * EPOCHS * mlp_s / 60
        total, total_mlp = total + minutes, total_mlp + minutes_mlp
        print(f"| {label} | {heads} | {1e3 * step_s:.1f} | {1e3 * mlp_s:.1f} | {minutes:.0f} | "
              f"{minutes_mlp:.0f} |")
    print(f"| sum | | | | {total:.0f} | {total_mlp:.0f} |")
    print(f"\nTraining alone, two models at a time on 2 cores: >= {total / 2:.0f} min "
          f"(MLP arithmetic alone: >= {total_mlp / 2:.0f} min); target for the whole command "
          f"<= 90 min.")


if __name__ == "__main__":
    main()
