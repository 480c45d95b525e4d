"""Each layer of one driving CNN member at the plan's batch: time and GFLOP/s, beside a GEMM.

The full driving plan's two ensembles (E2Es-DR, BNet-UP: ten CNNs each) train member by member
on the CPU (``abnet.nn.GroupedCNN``, strategy ``"members"``); this times one member's five
convolutions (Appendix B.3 layers, ``abnet.nn.CNN_LAYERS``) forward + backward at the plan's
batch of 4 windows x 32 frames (45 x 155 RGB, channels-last as in training; the first layer's
input needs no gradient) and reports the rate of each against a square float32 matrix
product, the best rate of this core. A member's five layers take ``total`` per step; the
ensemble's step is ten of them plus the LSTM, batch norm, the loss and Adam.

Run:  .venv/bin/python benchmarks/cnn_layers.py [--batch 128] [--repeats 7] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from abnet.nn import CNN_LAYERS


def timed(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=128, help="frames per step")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    n = 2048
    a, b = torch.randn(n, n, generator=gen), torch.randn(n, n, generator=gen)
    gemm = 2 * n**3 / timed(lambda: a @ b, args.repeats) / 1e9
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, torch {torch.__version__}, {args.threads} "
          f"thread(s), batch {args.batch}; float32 {n} x {n} matmul: {gemm:.1f} GFLOP/s")
    print("| layer | in -> out, kernel, stride | output | fwd+bwd [ms] | GFLOP/s | of the matmul |")
    print("|---|---|---|---|---|---|")
    x = torch.randn(args.batch, 3, 45, 155, generator=gen).contiguous(
        memory_format=torch.channels_last)
    total = 0.0
    for k, (c_in, c_out, kernel, stride, pad) in enumerate(CNN_LAYERS):
        weight = torch.randn(c_out, c_in, kernel, kernel, generator=gen, requires_grad=True)
        bias = torch.zeros(c_out, requires_grad=True)
        inp = x.detach().requires_grad_(k > 0)
        with torch.no_grad():
            out = F.conv2d(inp, weight, bias, stride, pad)
        grad = torch.ones_like(out)

        def step(inp=inp, weight=weight, bias=bias, stride=stride, pad=pad, grad=grad):
            F.conv2d(inp, weight, bias, stride, pad).backward(grad)

        seconds = timed(step, args.repeats)
        total += seconds
        macs = out.numel() * c_in * kernel * kernel
        flops = 2 * macs * (3 if k > 0 else 2)  # forward, weight gradient, input gradient
        rate = flops / seconds / 1e9
        print(f"| {k + 1} | {c_in} -> {c_out}, {kernel}, {stride} | {tuple(out.shape[1:])} | "
              f"{1e3 * seconds:.1f} | {rate:.1f} | {rate / gemm:.0%} |")
        x = torch.relu(out).contiguous(memory_format=torch.channels_last)
    print(f"total per member and step: {1e3 * total:.0f} ms (ten members: {10 * total:.2f} s)")


if __name__ == "__main__":
    main()
