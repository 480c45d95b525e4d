"""Training steps with and without the training loop's allocator settings (page faults, time).

``abnet.train`` keeps freed memory in the process (``abnet/train/_memory.py``: glibc's mmap
and trim thresholds). The settings belong to a process, so each side runs in its own fresh
process, the two alternating: ``ABNET_KEEP_FREED_MEMORY=0`` (glibc's defaults) and the
library's default. Each times ``--steps`` training steps (forward, loss, backward, fused
Adam; batch 128, float32) of a manipulator model after warm-up and reports the median step,
the minor page faults per step and the kernel (system) CPU time. Prints the per-round ratio.

Run:  .venv/bin/python benchmarks/malloc_faults.py [--rounds 3] [--steps 20]
          [--model abnet] [--heads 100] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys


def worker(args: argparse.Namespace) -> None:
    import resource
    import time

    import torch

    from abnet.models import build_policy
    from abnet.tasks import get_task
    from abnet.train._memory import keep_freed_memory

    applied = keep_freed_memory()
    torch.set_num_threads(args.threads)
    task = get_task("manipulator")
    env = task.make_env()
    torch.manual_seed(0)
    policy = build_policy(args.model, task.hocbf(env), env.obs_dim, hidden=task.hidden,
                          heads=args.heads).float()
    optimizer = torch.optim.Adam(policy.parameters(), 1e-3, fused=True)
    gen = torch.Generator().manual_seed(0)
    x = env.initial_state(128, generator=gen).to(torch.float32)
    z = torch.randn(128, env.obs_dim, generator=gen)
    u = torch.randn(128, env.control_dim, generator=gen)

    def step() -> None:
        optimizer.zero_grad()
        policy.training_loss(x, z, u).backward()
        optimizer.step()

    for _ in range(3):
        step()
    before, times = resource.getrusage(resource.RUSAGE_SELF), []
    for _ in range(args.steps):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    after = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"applied": applied, "step_ms": 1e3 * statistics.median(times),
                      "faults": (after.ru_minflt - before.ru_minflt) / args.steps,
                      "sys_s": after.ru_stime - before.ru_stime,
                      "user_s": after.ru_utime - before.ru_utime}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--model", default="abnet")
    parser.add_argument("--heads", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    sides = {"glibc defaults": "0", "abnet (kept freed memory)": "1"}
    results: dict[str, list[dict]] = {name: [] for name in sides}
    command = [sys.executable, __file__, "--worker", "--steps", str(args.steps), "--model",
               args.model, "--heads", str(args.heads), "--threads", str(args.threads)]
    for _ in range(args.rounds):
        for name, value in sides.items():
            env = dict(os.environ, ABNET_KEEP_FREED_MEMORY=value)
            out = subprocess.run(command, env=env, check=True, capture_output=True,
                                 text=True).stdout
            results[name].append(json.loads(out.strip().splitlines()[-1]))
    print(f"{args.model} ({args.heads} heads), {args.threads} thread(s), batch 128, "
          f"{args.steps} steps per process, {args.rounds} rounds")
    for name, runs in results.items():
        print(f"{name} (applied: {runs[0]['applied']}): step [ms] "
              + ", ".join(f"{r['step_ms']:.1f}" for r in runs) + "; faults per step "
              + ", ".join(f"{r['faults']:.0f}" for r in runs) + "; system CPU share "
              + ", ".join(f"{r['sys_s'] / (r['sys_s'] + r['user_s']):.0%}" for r in runs))
    slow, fast = results.values()
    print("glibc defaults / abnet per round: "
          + ", ".join(f"{a['step_ms'] / b['step_ms']:.2f}x" for a, b in zip(slow, fast,
                                                                             strict=True)))


if __name__ == "__main__":
    main()
