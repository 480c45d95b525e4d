"""Where ``solve_qp(method="general")`` becomes faster than ``method="explicit"``.

Usage::

    .venv/bin/python benchmarks/qp_switch.py            # q = 2, 3, 4 on CPU, batch 1024
    .venv/bin/python benchmarks/qp_switch.py --batch 2000 --repeats 7

Times forward + backward (a random linear loss of u, to F, A and b) on feasible CBF-shaped QPs
(tests/qp/qp_problems.py's construction), float64, median over repeats, one thread. For each q it
prints both times per m and the smallest m at which general wins; ``method="auto"`` uses the
explicit method below that point (``abnet.qp._check.AUTO_MAX_M``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from abnet.qp import solve_qp
from abnet.qp._check import EXPLICIT_MAX_CANDIDATES, num_candidates
from qp import cbf_batch  # benchmarks/qp.py: the same random CBF-QP family

f64 = torch.float64
GRID = {
    1: [4, 16, 64, 256],
    2: [6, 8, 11, 16, 24, 32, 48, 64, 96],
    3: [5, 7, 9, 12, 16, 20, 24],
    4: [4, 6, 8, 10, 12],
    5: [5, 6, 7, 8, 10],
}


def timed(method: str, problem, repeats: int) -> float:
    """Median seconds of one forward + backward."""
    H, F, A, b = problem
    c = torch.randn(F.shape, dtype=f64, generator=torch.Generator().manual_seed(1))
    times = []
    for _ in range(repeats + 1):  # the first run warms caches
        leaves = [t.clone().requires_grad_() for t in (F, A, b)]
        start = time.perf_counter()
        (solve_qp(H, *leaves, method=method) * c).sum().backward()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--q", type=int, nargs="*", default=sorted(GRID))
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"batch {args.batch}, float64, CPU, 1 thread, median of {args.repeats} fwd+bwd (ms)")
    for q in args.q:
        crossing = None
        print(f"\nq = {q}\n   m  candidates  explicit   general")
        for m in GRID.get(q, range(q, 4 * q)):
            if num_candidates(m, q) > EXPLICIT_MAX_CANDIDATES:
                break
            problem = cbf_batch(args.batch, m, 0, q=q)
            t_e = timed("explicit", problem, args.repeats)
            t_g = timed("general", problem, args.repeats)
            print(f"{m:4d}  {num_candidates(m, q):10d}  {1e3 * t_e:8.2f}  {1e3 * t_g:8.2f}")
            if t_g < t_e:
                crossing = m
                break
        verdict = f"general faster from m = {crossing}" if crossing else "explicit faster"
        print(f"q = {q}: {verdict}")


if __name__ == "__main__":
    main()
