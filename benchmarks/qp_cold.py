"""What a ``solve_qp`` call costs right after other work: the "cold" column of ``qp.py``.

Usage::

    .venv/bin/python benchmarks/qp_cold.py [--m 2] [--batch 1024] [--repeats 15]

Times one forward + backward of ``solve_qp(method="explicit")`` (the call of
``benchmarks/qp.py``, CBF-shaped QPs, float64, 1 thread) right after each of: another such
call (warm), a 50 ms sleep, a qpth call on the same problems, ~5 ms of pure Python, a large
torch allocation, and ``gc.collect()``. Medians and minima over ``--repeats`` calls. The work
in between shares nothing with the call but the CPU's caches and clock, so a gap between the
warm and the other rows is the cost of a call whose code and data are no longer cached.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time

import torch

from qp import cbf_batch, forward_backward, solvers


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--m", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    H, F, A, b = cbf_batch(args.batch, args.m, seed=1000 * args.m + args.batch)
    c = torch.randn(args.batch, 2, generator=torch.Generator().manual_seed(0),
                    dtype=torch.float64)
    methods = solvers()

    def call(name):
        return lambda: forward_backward(methods[name], H, F, A, b, c)

    explicit = call("explicit")
    before = {
        "another explicit call (warm)": explicit,
        "a 50 ms sleep": lambda: time.sleep(0.05),
        "~5 ms of pure Python": lambda: sum(range(200_000)),
        "a 128 MB torch allocation": lambda: torch.randn(4000, 4000, dtype=torch.float64).sum(),
        "gc.collect()": gc.collect,
    }
    if "qpth" in methods:
        before["a qpth call"] = call("qpth")
    for _ in range(20):
        explicit()
    print(f"solve_qp explicit, fwd+bwd, m = {args.m}, batch {args.batch}, 1 thread; ms")
    print("| right after | median | min |\n|---|---|---|")
    for name, work in before.items():
        times = []
        for _ in range(args.repeats):
            work()
            times.append(timed(explicit))
        print(f"| {name} | {statistics.median(times):.2f} | {min(times):.2f} |")


if __name__ == "__main__":
    main()
