"""Can a CNN read the driving labels off single frames? A learnability probe.

Usage::

    .venv/bin/python benchmarks/driving_probe.py DATA_DIR [--steps 600]

``DATA_DIR`` is an episode folder of ``abnet.data.generate_driving_dataset`` (e.g. the
``data`` folder of ``abnet reproduce driving``). Trains the Appendix B.3 CNN (no dropout)
plus a 64-unit layer on single frames -> (u1, u2) with Adam 1e-3 on batches of 32 from 5/6 of
the frames, and prints the held-out R² of each control every 100 steps. R² near 0 means the
controls are not predictable from one frame at this data size: the acceleration and the
steering *rate* depend on the speed and the steering angle, which a frame does not show.
"""

from __future__ import annotations

import argparse
import time

import torch

from abnet.data import DrivingDataset
from abnet.train._driving_models import GroupedCNN


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    data = DrivingDataset(args.data)
    n = len(data.controls)
    frames, u = data.render(torch.arange(n)), data.controls
    cnn = GroupedCNN(1, dropout=0.0)
    head = torch.nn.Sequential(torch.nn.Linear(cnn.out_features, 64), torch.nn.ReLU(),
                               torch.nn.Linear(64, 2))
    opt = torch.optim.Adam([*cnn.parameters(), *head.parameters()], lr=1e-3)
    perm = torch.randperm(n)
    split = 5 * n // 6
    train, test = perm[:split], perm[split:]
    start = time.perf_counter()
    for step in range(args.steps):
        batch = train[torch.randint(0, split, (32,))]
        loss = (head(cnn(frames[batch][None])[0]) - u[batch]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == args.steps - 1:
            with torch.no_grad():
                pred = head(cnn(frames[test][None])[0])
            r2 = 1 - (pred - u[test]).square().mean(0) / u[test].var(0)
            print(f"step {step:4d}  train loss {loss.item():.4f}  held-out R2 u1 {r2[0]:+.3f} "
                  f"u2 {r2[1]:+.3f}  ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
