"""One driving training step per model kind: frames/s of forward + loss + backward + Adam.

A batch is what ``train_driving`` feeds by default: 16 windows of 32 frames (45 x 155 RGB;
``--batch`` / ``--seq-len`` change it: the step cost is close to linear in the frames) from
NMPC episodes (``--data``, served from the dataset's ``uint8`` frame cache as in
training), the LSTM from zero at each window, the expert's controls as the teacher-forced QP
reference and the next state's (v, delta) as target labels. Every trainable kind is built
with its default members and options, its weights in channels-last order as in training.
Each (threads, kind) is timed over ``--steps`` steps after one warm-up step on a batch of 2
windows of 8 frames; the median step gives frames/s = batch x seq-len / step seconds. The
process keeps freed memory as ``fit`` does (``abnet.train._memory``).

``--strategies grouped members`` times the models with several CNNs (E2Es-DR, BNet-UP) both
ways, side by side: their CNNs as one grouped convolution per layer, and member by member
(``GroupedCNN.strategy``; ``"auto"``, the default, is what training runs). The strategies
take turns step by step on the same batches, from the same initial weights, so a busy
machine slows both alike; the ratio column is the first strategy's step over the last's.

``--project`` turns the timed steps into the full plan's training time: seconds per model
(its step x the plan's optimiser steps) and the wall time of the jobs started in the plan's
order on ``--workers`` one-thread workers, per strategy. It is a projection: it leaves out
the validation passes, and two processes side by side may run slower per step than one.

``--profile`` adds a breakdown of one step of ``bnet`` and ``abnet`` (10 heads; or of
``--profile-kinds``): frame
serving (cache) against rendering the same frames, the forward time spent in the CNN, the
LSTM, the HOCBF rows and the QP (timed by wrapping those calls), the rest of the forward,
the backward and the optimiser step.

Run:  .venv/bin/python benchmarks/driving_step.py --data DIR [--threads 1 2] [--steps 3]
      [--batch 16] [--seq-len 32] [--kinds bnet abnet] [--strategies grouped members]
      [--project] [--profile]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from collections import defaultdict
from contextlib import contextmanager

import torch

import abnet.nn._abnet as abnet_layer
from abnet.cbf import HOCBF
from abnet.data import DrivingDataset
from abnet.envs.driving import render_frames
from abnet.models import DRIVING_MODELS, build_driving_model
from abnet.tasks._benchmarks import DRIVING_TRAIN_ORDER, driving_plan
from abnet.train._driving import episode_windows
from abnet.train._memory import keep_freed_memory


def make_batch(data: DrivingDataset, generator: torch.Generator, batch: int,
               seq_len: int) -> tuple:
    """One training batch of ``batch`` random windows of ``seq_len`` frames."""
    lengths = torch.bincount(data.episode_of)
    starts = torch.cumsum(lengths, 0) - lengths
    windows = episode_windows(starts, lengths, seq_len, generator)
    rows = windows[torch.randperm(windows.shape[0], generator=generator)[:batch]]
    frames = data.render(rows.reshape(-1)).reshape(*rows.shape, *data.frame_shape)
    scenario = data.scenario.index(data.episode_of[rows[:, 0]])
    return rows, frames, data.states[rows], scenario, data.controls[rows], data.targets()[rows]


def one_step(net, optimizer, batch) -> dict[str, float]:
    """Forward + loss, backward and Adam step; seconds of each."""
    _, frames, x, scenario, u_star, labels = batch
    t0 = time.perf_counter()
    out = net(frames, x, scenario, u_expert=u_star)
    loss = net.loss(out, u_star, labels)
    t1 = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    t2 = time.perf_counter()
    optimizer.step()
    t3 = time.perf_counter()
    return {"forward": t1 - t0, "backward": t2 - t1, "optimizer": t3 - t2, "step": t3 - t0}


def build(kind: str, strategy: str = "auto"):
    torch.manual_seed(0)
    net = build_driving_model(kind).train()
    net.to(memory_format=torch.channels_last)
    net.cnn.strategy = strategy
    return net, torch.optim.Adam(net.parameters(), lr=1e-3)


def time_kinds(data, kinds, threads, steps, batch, seq_len,
               strategies=("auto",)) -> dict[tuple[int, str, str], float]:
    """Median step seconds of each (threads, kind, strategy).

    Kinds with one CNN run only ``"auto"``; the others every strategy, taking turns.
    """
    result = {}
    for n in threads:
        torch.set_num_threads(n)
        for kind in kinds:
            nets = {s: build(kind, s) for s in strategies}
            if next(iter(nets.values()))[0].cnn.heads == 1:
                nets = {"auto": build(kind)}
            gen = torch.Generator().manual_seed(1)
            warm = make_batch(data, gen, 2, 8)
            for net, opt in nets.values():
                one_step(net, opt, warm)
            times: dict[str, list[float]] = {s: [] for s in nets}
            for _ in range(steps):
                b = make_batch(data, gen, batch, seq_len)
                for s, (net, opt) in nets.items():
                    times[s].append(one_step(net, opt, b)["step"])
            for s, t in times.items():
                result[n, kind, s] = statistics.median(t)
                print(f"  {n} thread(s) {kind:9s} {s:8s} {result[n, kind, s]:7.3f} s/step "
                      f"({' '.join(f'{v:.2f}' for v in t)})", flush=True)
    return result


@contextmanager
def timed(owner, name: str, into: dict[str, float], label: str):
    """Add the wall time of every call of ``owner.name`` to ``into[label]``."""
    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            into[label] += time.perf_counter() - t0

    setattr(owner, name, wrapper)
    try:
        yield
    finally:
        setattr(owner, name, original)


def profile(data, kind: str, steps: int, size: int, seq_len: int) -> dict[str, float]:
    """Mean seconds per step of each part of one training step of ``kind``."""
    net, opt = build(kind)
    gen = torch.Generator().manual_seed(2)
    one_step(net, opt, make_batch(data, gen, 2, 8))  # warm-up
    parts: dict[str, float] = defaultdict(float)
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = make_batch(data, gen, size, seq_len)
        parts["frames from the cache"] += time.perf_counter() - t0
        rows = batch[0].reshape(-1)
        t0 = time.perf_counter()
        sc = data.scenario.index(data.episode_of[rows])
        render_frames(data.states[rows], sc.road, sc.obstacle, sc.appearance, data.camera)
        parts["(rendering them instead)"] += time.perf_counter() - t0
        with timed(net.cnn, "forward", parts, "forward: CNN"), \
                timed(net.lstm, "forward", parts, "forward: LSTM"), \
                timed(HOCBF, "rows", parts, "forward: HOCBF terms + rows"), \
                timed(HOCBF, "terms", parts, "forward: HOCBF terms + rows"), \
                timed(abnet_layer, "solve_qp", parts, "forward: QP"):
            times = one_step(net, opt, batch)
        for key in ("forward", "backward", "optimizer"):
            parts[key] += times[key]
    out = {k: v / steps for k, v in parts.items()}
    inner = sum(v for k, v in out.items() if k.startswith("forward: "))
    out["forward: rest (heads, loss, glue)"] = out["forward"] - inner
    return out


def plan_steps(batch: int, seq_len: int) -> int:
    """Optimiser steps of one model in the full driving plan (every episode kept)."""
    plan = driving_plan(False)
    val = max(1, round(0.1 * plan.episodes))  # train_driving's default val_fraction
    windows = (plan.episodes - val) * math.ceil(plan.steps / seq_len)
    return plan.epochs * math.ceil(windows / batch)


def project(result, kinds, strategies, threads, batch, seq_len, workers) -> None:
    """Training seconds per model of the full plan (timed step x steps) and the wall time of
    its jobs started in the plan's order on ``workers`` one-thread workers, for each
    strategy of the several-CNN models. A projection: no validation passes, no slowdown of
    processes side by side."""
    plan = driving_plan(False)
    if (batch, seq_len) != (plan.batch_size, plan.seq_len):
        print(f"\n(--project: the full plan trains batches of {plan.batch_size} x "
              f"{plan.seq_len} frames; these steps are {batch} x {seq_len})")
    steps = plan_steps(batch, seq_len)
    order = [k for k in DRIVING_TRAIN_ORDER if k in kinds]
    print(f"\nfull plan, {steps} steps per model, {workers} workers of 1 thread "
          f"({threads} thread(s) timed), jobs in the order {', '.join(order)}:")
    for s in dict.fromkeys(strategies):
        seconds = {k: steps * result.get((threads, k, s), result.get((threads, k, "auto"),
                                                                     math.nan))
                   for k in order}
        free = [0.0] * workers
        for k in order:  # each job to the worker free first, as the pool hands them out
            i = free.index(min(free))
            free[i] += seconds[k]
        print(f"  {s:8s}: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())
              + f" s; {sum(seconds.values()):.0f} core-s, wall {max(free):.0f} s "
              f"= {max(free) / 60:.1f} min")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="episode folder of generate_driving_dataset")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch", type=int, default=16, help="windows per step")
    parser.add_argument("--seq-len", type=int, default=32, help="frames per window")
    parser.add_argument("--kinds", nargs="+", default=[k for k, v in DRIVING_MODELS.items()
                                                       if v[2]])
    parser.add_argument("--strategies", nargs="+", default=["auto"],
                        choices=["auto", "grouped", "members"],
                        help="GroupedCNN strategies of the several-CNN models, side by side")
    parser.add_argument("--profile", action="store_true", help="a breakdown of one step")
    parser.add_argument("--project", action="store_true",
                        help="the full plan's training time from the timed steps (--batch 4)")
    parser.add_argument("--workers", type=int, default=2, help="workers of --project")
    parser.add_argument("--profile-kinds", nargs="+", default=["bnet", "abnet"],
                        help="the kinds --profile breaks down")
    args = parser.parse_args()
    frames = args.batch * args.seq_len
    keep_freed_memory()  # as fit does

    t0 = time.perf_counter()
    data = DrivingDataset(args.data)
    data.render(torch.arange(1))  # fills the frame cache
    print(f"{len(data)} frames of {len(data.episode_ids)} episodes ({len(data.dropped)} failed "
          f"dropped), cache filled in {time.perf_counter() - t0:.1f} s "
          f"({torch.get_num_threads()} threads)")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch "
          f"{torch.__version__}; batch {args.batch} windows x {args.seq_len} frames = "
          f"{frames} frames")
    result = time_kinds(data, args.kinds, args.threads, args.steps, args.batch, args.seq_len,
                        tuple(args.strategies))
    several = len(args.strategies) > 1
    head = "| model | members | strategy | " + " | ".join(
        f"{n} thread{'s' if n > 1 else ''}: s/step | frames/s" for n in args.threads) + " |"
    if several:
        head += f" {args.strategies[0]} / {args.strategies[-1]} |"
    print()
    print(head)
    print("|" + "---|" * (3 + 2 * len(args.threads) + several))
    for kind in args.kinds:
        names = [s for s in args.strategies if (args.threads[0], kind, s) in result] or ["auto"]
        for s in names:
            cells = [f"{result[n, kind, s]:.2f} | {frames / result[n, kind, s]:.0f}"
                     for n in args.threads]
            line = f"| {kind} | {DRIVING_MODELS[kind][1]} | {s} | " + " | ".join(cells) + " |"
            if several:
                ratio = (result[args.threads[0], kind, names[0]]
                         / result[args.threads[0], kind, names[-1]])
                line += f" {ratio:.2f}x |" if len(names) > 1 else " |"
            print(line)
    if args.project:
        project(result, args.kinds, args.strategies, args.threads[0], args.batch, args.seq_len,
                args.workers)
    if args.profile:
        torch.set_num_threads(args.threads[0])
        for kind in args.profile_kinds:
            parts = profile(data, kind, args.steps, args.batch, args.seq_len)
            print(f"\n{kind} step breakdown ({args.threads[0]} thread(s), mean of "
                  f"{args.steps} steps):")
            for key, value in parts.items():
                print(f"  {key:38s} {value:7.3f} s")


if __name__ == "__main__":
    main()
