"""How torch's intra-op thread count behaves on a quiet and on a shared machine.

    python benchmarks/threads.py [--busy 2] [--repeats 3]

Runs one fixed workload (train ABNet-10 for one epoch on 20 generated 2D-robot trajectories,
then 100 closed-loop runs) in a fresh process per measurement, with 1 and with
``os.cpu_count()`` torch threads, first alone and then beside ``--busy`` CPU-bound
processes (pure-Python loops standing in for "other jobs on the machine"). Prints the median
wall time of each case and the slowdown the busy neighbours cause.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import time

WORKLOAD = r"""
import time, torch
torch.set_num_threads({threads})
from abnet.data import select_test_trajectory
from abnet.envs import Robot2D
from abnet.eval import evaluate
from abnet.experts import generate_dataset
from abnet.train import train
env = Robot2D()
data = generate_dataset(env, n_trajectories=20, seed=0, explore=0.1)
test = select_test_trajectory(generate_dataset(env, n_trajectories=1, seed=1000))
t0 = time.perf_counter()
trained = train("robot2d", "abnet", heads=10, data=data, epochs=1, seed=0, progress=False)
evaluate(trained.policy, env, test, trained.stats, runs=100)
print(time.perf_counter() - t0)
"""


def _burn(stop: mp.Event) -> None:
    x = 0
    while not stop.is_set():
        for i in range(100_000):
            x += i * i


def _measure(threads: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", WORKLOAD.format(threads=threads)],
                             capture_output=True, text=True, check=True)
        times.append(float(out.stdout.strip().splitlines()[-1]))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--busy", type=int, default=2, help="CPU-bound neighbour processes")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    counts = sorted({1, cores})
    print(f"{cores} cores; workload: ABNet-10, 1 epoch on 20 robot trajectories + 100 "
          f"closed-loop runs; median of {args.repeats}")
    alone = {t: _measure(t, args.repeats) for t in counts}
    stop = mp.Event()
    burners = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(args.busy)]
    for p in burners:
        p.start()
    time.sleep(1.0)
    try:
        busy = {t: _measure(t, args.repeats) for t in counts}
    finally:
        stop.set()
        for p in burners:
            p.join()
    print(f"{'threads':>7} {'alone s':>8} {'beside ' + str(args.busy) + ' busy s':>16} "
          f"{'slowdown':>9}")
    for t in counts:
        print(f"{t:>7} {alone[t]:>8.2f} {busy[t]:>16.2f} {busy[t] / alone[t]:>8.1f}x")


if __name__ == "__main__":
    main()
