"""Time one SafetyFilter call on the 2D robot and the manipulator, side by side.

    python benchmarks/filter_step.py

Batch 1 (one Gymnasium step; eager HOCBF terms and traced ones, ``trace=True``, which only
batch-1 calls use) and batch 1,024 (a vectorised rollout); medians of repeated calls after
warm-up, on one thread.
"""

from __future__ import annotations

import statistics
import time

import torch

from abnet.cbf import SafetyFilter
from abnet.envs import Manipulator, Robot2D


def median_ms(fn, repeats: int) -> float:
    for _ in range(20):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread; median ms per call")
    print(f"{'env':12s} {'batch':>6s} {'eager':>8s} {'traced':>8s}")
    for env in (Robot2D(), Manipulator()):
        gen = torch.Generator().manual_seed(0)
        x1 = env.initial_state(1)
        lo, hi = env.control_bounds
        for batch in (1, 1024):
            x = x1.expand(batch, -1) + 0.01 * torch.randn(batch, x1.shape[-1], generator=gen,
                                                          dtype=x1.dtype)
            u = lo + (hi - lo) * torch.rand(batch, lo.numel(), generator=gen, dtype=x1.dtype)
            row = []
            for trace in (False, True) if batch == 1 else (False,):
                filt = SafetyFilter.from_env(env, trace=trace)
                row.append(median_ms(lambda f=filt, x=x, u=u: f(x, u), 300 if batch == 1 else 50))
            traced = f"{row[1]:8.3f}" if len(row) > 1 else f"{'-':>8s}"
            print(f"{env.name:12s} {batch:6d} {row[0]:8.3f} {traced}")


if __name__ == "__main__":
    main()
