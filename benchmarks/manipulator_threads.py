"""ABNet-100's training step at the full manipulator plan's shapes on 1 and 2 torch threads.

The full plan's training time is set by ABNet-100 (BENCHMARKS.md, section 3). This times its
step (forward, loss, backward, Adam; batch 128, observation 6, hidden (128, 256, 128, 128, 32,
32), float32) on 1 and 2 threads and with torch's default and fused Adam kernels
(``TrainConfig.fused_adam``), and with the fused kernel and an out-of-place ReLU (the
library's ``StackedMLP`` runs its ReLU in place), all six taking turns, and prints the medians
and their ratios per round: what a schedule that trains ABNet-100 alone on both cores, the
fused kernel and the in-place ReLU buy. The optimiser step alone is timed too.

Run:  .venv/bin/python benchmarks/manipulator_threads.py [--rounds 3] [--steps 8]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from abnet.models import build_policy
from abnet.tasks import get_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=8, help="timed steps per thread count")
    parser.add_argument("--batch", type=int, default=128)
    args = parser.parse_args()
    task = get_task("manipulator")
    env = task.make_env()
    torch.manual_seed(0)
    models = {}
    for kernel, fused, in_place in (("default", False, True), ("fused", True, True),
                                    ("fused, ReLU out of place", True, False)):
        torch.manual_seed(0)
        policy = build_policy("abnet", task.hocbf(env), env.obs_dim, hidden=task.hidden,
                              heads=100).float()
        for module in policy.modules():
            if isinstance(module, torch.nn.ReLU):
                module.inplace = in_place
        optimizer = torch.optim.Adam(policy.parameters(), 1e-3, **({"fused": True} if fused
                                                                    else {}))
        models[kernel] = (policy, optimizer)
    gen = torch.Generator().manual_seed(0)
    x = env.initial_state(args.batch, generator=gen).to(torch.float32)
    z = torch.randn(args.batch, env.obs_dim, generator=gen)
    u = torch.randn(args.batch, env.control_dim, generator=gen)

    def step(policy, optimizer) -> float:
        optimizer.zero_grad()
        policy.training_loss(x, z, u).backward()
        start = time.perf_counter()
        optimizer.step()
        return time.perf_counter() - start

    medians: dict[tuple[int, str], list[tuple[float, float]]] = {
        (threads, kernel): [] for threads in (1, 2) for kernel in models}
    for _ in range(args.rounds):
        for threads, kernel in medians:
            torch.set_num_threads(threads)
            step(*models[kernel])
            step(*models[kernel])
            times, updates = [], []
            for _ in range(args.steps):
                start = time.perf_counter()
                updates.append(step(*models[kernel]))
                times.append(time.perf_counter() - start)
            medians[threads, kernel].append((statistics.median(times),
                                             statistics.median(updates)))
    for (threads, kernel), values in medians.items():
        print(f"{threads} thread(s), {kernel} Adam: step [ms] "
              + ", ".join(f"{1e3 * v[0]:.1f}" for v in values) + "; Adam's step alone [ms] "
              + ", ".join(f"{1e3 * v[1]:.1f}" for v in values))
    for kernel in models:
        ratios = [a[0] / b[0] for a, b in zip(medians[1, kernel], medians[2, kernel],
                                              strict=True)]
        print(f"{kernel} Adam, 1 / 2 threads per round: "
              + ", ".join(f"{r:.2f}x" for r in ratios))
    for threads in (1, 2):
        for slow, fast in (("default", "fused"), ("fused, ReLU out of place", "fused")):
            ratios = [a[0] / b[0] for a, b in zip(medians[threads, slow],
                                                  medians[threads, fast], strict=True)]
            print(f"{threads} thread(s), {slow} / {fast} (ReLU in place) per round: "
                  + ", ".join(f"{r:.2f}x" for r in ratios))


if __name__ == "__main__":
    main()
