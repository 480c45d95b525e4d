"""One ABNet training step: stacked heads + one batched QP vs a Python loop over BarrierNets.

Model: the paper's 2D robot (unicycle, obstacle b = (x - 40)^2 + (y - 15)^2 - 36, relative
degree 2), each head an MLP [5, 128, 32, 32, 3] (2 reference controls + the top penalty
p_{2,k}), the lower penalty p_1 from one shared branch [5, 128, 32, 32, 1]. One step is
forward + MSE loss + backward + Adam step at batch 64 in float64 on the CPU.

``abnet.nn.ABNet`` evaluates all heads with batched matmuls and solves all h * B QPs in one
``solve_qp`` call. The baseline is the same model written the way the reference code is
structured: h separate BarrierNet modules of ``nn.Linear`` layers, called in a Python loop,
one ``solve_qp`` call per head. Both share the HOCBF terms computed once per batch (which
favours the loop baseline) and the same weights (checked: same output). The two are timed
alternately, step by step, so background load affects both alike.

``--compile`` also times the ABNet step with forward + loss under
``torch.compile(fullgraph=True, backend="aot_eager")`` (backward through the AOTAutograd
graph, then the Adam step), at the first ``--threads`` value and every ``--heads``. The
compiled model's HOCBF uses ``autodiff="forward"`` (the default reverse mode takes
``torch.autograd.grad`` inside the forward pass, which Dynamo does not trace), so it is timed
against eager steps of both the forward-mode model (the same computation) and the default
reverse-mode one, all three with the same weights and interleaved step by step. The first
compiled call (Dynamo tracing + AOTAutograd) is reported separately.

Run:  .venv/bin/python benchmarks/abnet_step.py [--steps 20] [--heads 10 100] [--out PATH]
      [--compile]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from torch import nn

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint
from abnet.nn import ABNet
from abnet.qp import solve_qp

BATCH, IN, HIDDEN, Q = 64, 5, (128, 32, 32), 2
DT = torch.float64


def robot_hocbf(autodiff: str = "reverse") -> HOCBF:
    def f(x):
        v, th = x[..., 3], x[..., 2]
        zero = torch.zeros_like(v)
        return torch.stack([v * torch.cos(th), v * torch.sin(th), zero, zero], dim=-1)

    def g(x):
        gm = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        gm[2, 0] = gm[3, 1] = 1.0
        return gm.expand(*x.shape[:-1], 4, 2)

    def b(x):
        return (x[..., 0] - 40.0) ** 2 + (x[..., 1] - 15.0) ** 2 - 36.0

    system = ControlAffineSystem(f, g, state_dim=4, control_dim=2)
    return HOCBF(system, [SafetyConstraint(b, relative_degree=2, name="obstacle")],
                 autodiff=autodiff)


def mlp(sizes: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(n_in, n_out, dtype=DT))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class LoopBarrierNet(nn.Module):
    """One head as in the reference code: its own nn.Linear MLP and its own QP solve."""

    def __init__(self) -> None:
        super().__init__()
        self.net = mlp((IN, *HIDDEN, Q + 1))

    def forward(self, z, hocbf, terms):
        out = self.net(z)
        top = 4.0 * torch.sigmoid(out[:, Q:])
        A, b = hocbf.rows(terms, top)
        return solve_qp(None, -out[:, :Q], A, b)


class LoopABNet(nn.Module):
    """The same ABNet as ``abnet.nn.ABNet`` with a Python loop over separate heads."""

    def __init__(self, hocbf: HOCBF, heads: int) -> None:
        super().__init__()
        self.hocbf = hocbf
        self.heads = nn.ModuleList(LoopBarrierNet() for _ in range(heads))
        self.lower = mlp((IN, *HIDDEN, 1))
        self.theta = nn.Parameter(torch.zeros(heads, dtype=DT))

    def forward(self, x, z):
        lower = 4.0 * torch.sigmoid(self.lower(z)).unsqueeze(-1)  # (B, J=1, M_low=1)
        terms = self.hocbf.terms(x, lower)
        w = torch.softmax(self.theta, 0)
        return sum(w[k] * head(z, self.hocbf, terms) for k, head in enumerate(self.heads))

    @torch.no_grad()
    def copy_from(self, model: ABNet) -> None:
        for k, head in enumerate(self.heads):
            lins = [m for m in head.net if isinstance(m, nn.Linear)]
            for lin, w, b in zip(lins, model.trunk.weights, model.trunk.biases, strict=True):
                lin.weight.copy_(w[k].T)
                lin.bias.copy_(b[k, 0])
        lins = [m for m in self.lower if isinstance(m, nn.Linear)]
        branch = model.lower_branch
        for lin, w, b in zip(lins, branch.weights, branch.biases, strict=True):
            lin.weight.copy_(w[0].T)
            lin.bias.copy_(b[0, 0])
        self.theta.copy_(model.theta)


def batch(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    ang = torch.rand(BATCH, generator=gen, dtype=DT) * 2 * torch.pi
    rad = 6.5 + 10 * torch.rand(BATCH, generator=gen, dtype=DT)
    th = (torch.rand(BATCH, generator=gen, dtype=DT) * 2 - 1) * torch.pi
    v = 0.5 + 2 * torch.rand(BATCH, generator=gen, dtype=DT)
    x = torch.stack([40 + rad * torch.cos(ang), 15 + rad * torch.sin(ang), th, v], -1)
    goal = torch.randn(BATCH, 1, generator=gen, dtype=DT)
    z = torch.cat([x, goal], -1)  # observation: state and goal, as in the paper
    target = torch.randn(BATCH, Q, generator=gen, dtype=DT)
    return x, z, target


def step(model: nn.Module, opt: torch.optim.Optimizer, x, z, target) -> float:
    t0 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss = nn.functional.mse_loss(model(x, z), target)
    loss.backward()
    opt.step()
    return (time.perf_counter() - t0) * 1e3


def run(heads: int, steps: int, warmup: int) -> dict[str, float]:
    hocbf = robot_hocbf()
    torch.manual_seed(0)
    stacked = ABNet(hocbf, IN, hidden=HIDDEN, heads=heads, dtype=DT)
    loop = LoopABNet(hocbf, heads)
    loop.copy_from(stacked)
    x, z, target = batch(1)
    diff = (stacked(x, z) - loop(x, z)).abs().max().item()
    opts = {"stacked": torch.optim.Adam(stacked.parameters(), lr=1e-3),
            "loop": torch.optim.Adam(loop.parameters(), lr=1e-3)}
    models = {"stacked": stacked, "loop": loop}
    times: dict[str, list[float]] = {"stacked": [], "loop": []}
    for i in range(warmup + steps):
        x, z, target = batch(100 + i)
        for name in ("stacked", "loop"):  # alternate: background load hits both alike
            ms = step(models[name], opts[name], x, z, target)
            if i >= warmup:
                times[name].append(ms)
    med = {name: statistics.median(t) for name, t in times.items()}
    return {"heads": heads, "stacked": med["stacked"], "loop": med["loop"],
            "stacked_min": min(times["stacked"]), "loop_min": min(times["loop"]),
            "ratio": med["loop"] / med["stacked"], "diff": diff}


def compiled_cost(heads: int, steps: int, warmup: int) -> dict[str, float]:
    """Eager vs ``torch.compile(fullgraph=True, backend="aot_eager")`` of one ABNet step.

    Returns the first compiled call's time in s (``first``), the medians in ms/step of the
    compiled step and of the eager steps with forward- and reverse-mode HOCBF autodiff, the
    ratios eager / compiled and the max abs difference of the three first losses.
    """
    torch.manual_seed(0)
    models = {"reverse": ABNet(robot_hocbf("reverse"), IN, hidden=HIDDEN, heads=heads, dtype=DT)}
    for name in ("forward", "compiled"):
        models[name] = ABNet(robot_hocbf("forward"), IN, hidden=HIDDEN, heads=heads, dtype=DT)
        models[name].load_state_dict(models["reverse"].state_dict())
    compiled_model = models["compiled"]

    def loss_fn(x, z, target):
        return nn.functional.mse_loss(compiled_model(x, z), target)

    compiled = torch.compile(loss_fn, fullgraph=True, backend="aot_eager")
    losses = {"compiled": lambda x, z, t: compiled(x, z, t)}
    for name in ("reverse", "forward"):
        losses[name] = lambda x, z, t, m=models[name]: nn.functional.mse_loss(m(x, z), t)
    opts = {name: torch.optim.Adam(m.parameters(), lr=1e-3) for name, m in models.items()}

    def one(name: str, x, z, target) -> tuple[float, float]:
        t0 = time.perf_counter()
        opts[name].zero_grad(set_to_none=True)
        loss = losses[name](x, z, target)
        loss.backward()
        opts[name].step()
        return time.perf_counter() - t0, loss.item()

    x, z, target = batch(1)
    first, loss_c = one("compiled", x, z, target)  # trace: forward and backward graphs
    diff = max(abs(one(name, x, z, target)[1] - loss_c) for name in ("reverse", "forward"))
    times: dict[str, list[float]] = {name: [] for name in models}
    for i in range(warmup + steps):
        x, z, target = batch(100 + i)
        for name in ("reverse", "forward", "compiled"):  # alternate: load hits all alike
            sec, _ = one(name, x, z, target)
            if i >= warmup:
                times[name].append(sec * 1e3)
    med = {name: statistics.median(t) for name, t in times.items()}
    return {"heads": heads, "first": first, **med,
            "ratio_forward": med["forward"] / med["compiled"],
            "ratio_reverse": med["reverse"] / med["compiled"], "diff": diff}


def compiled_line(r: dict[str, float], threads: int, steps: int) -> str:
    return (
        f"threads={threads} heads={int(r['heads']):4d}  torch.compile(fullgraph=True, "
        f"backend='aot_eager') of forward + loss: first call (tracing) {r['first']:.0f} s; "
        f"then {r['compiled']:.1f} ms/step vs eager {r['forward']:.1f} ms/step (same "
        f"forward-mode HOCBF, eager/compiled {r['ratio_forward']:.2f}x) and eager "
        f"{r['reverse']:.1f} ms/step (default reverse mode, {r['ratio_reverse']:.2f}x); "
        f"median of {steps} interleaved steps (max |first loss diff| {r['diff']:.1e})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--heads", type=int, nargs="+", default=[10, 100])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch intra-op thread counts to measure with")
    parser.add_argument("--compile", action="store_true",
                        help="also time the step under torch.compile(fullgraph=True) "
                             "(tracing takes minutes per heads value)")
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).parent / "results" / "abnet_step.md")
    args = parser.parse_args()
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for h in args.heads:
            r = run(h, args.steps, args.warmup)
            r["threads"] = threads
            rows.append(r)
            print(f"threads={threads} heads={h:4d}  ABNet (stacked, one solve_qp) "
                  f"{r['stacked']:8.1f} ms/step   loop of BarrierNets {r['loop']:8.1f} ms/step"
                  f"   speed-up {r['ratio']:5.1f}x   (max |u diff| {r['diff']:.1e})")
    compiled_rows = []
    if args.compile:
        torch.set_num_threads(args.threads[0])
        for h in args.heads:
            compiled_rows.append(compiled_line(compiled_cost(h, args.steps, args.warmup),
                                               args.threads[0], args.steps))
            print(compiled_rows[-1])
    load = os.getloadavg()
    lines = [
        "# ABNet training step: stacked heads vs a Python loop over BarrierNets",
        "",
        "One step = forward + MSE loss + backward + Adam step; 2D-robot heads [5, 128, 32, 32, 3]"
        " (2 reference controls + top penalty), shared lower-penalty branch [5, 128, 32, 32, 1],"
        f" batch {BATCH}, float64, CPU. Median (and min) of {args.steps} steps after"
        f" {args.warmup} warm-up steps, the two models timed alternately.",
        "",
        "| threads | heads | ABNet stacked, one solve_qp (ms/step) | loop of BarrierNets, "
        "solve_qp per head (ms/step) | speed-up | max abs u difference |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['threads']} | {r['heads']} | {r['stacked']:.1f} (min {r['stacked_min']:.1f})"
            f" | {r['loop']:.1f} (min {r['loop_min']:.1f}) | {r['ratio']:.1f}x | {r['diff']:.1e} |"
        )
    if compiled_rows:
        lines += ["", "Compiled step (`--compile`; one step = forward + MSE loss + backward + "
                  "Adam step as above, weights shared by the three variants):", ""]
        lines += [f"- {row}" for row in compiled_rows]
    lines += [
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__}; load average at the end "
        f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (above ~1 means other processes "
        "shared the cores, making absolute numbers noisy; the ratio is more stable because "
        "the two models were timed alternately). When other processes hold the cores, "
        "2-thread runs stall in parallel regions (the loop baseline, with many more small "
        "kernels, suffers most); the 1-thread rows are the fairer comparison there.",
        "",
        "For scale: the authors' own ABNet-100 implementation takes 146 ms/step on this machine "
        "(figure from the task brief; not measured by this script).",
        "",
        "Reproduce: `.venv/bin/python benchmarks/abnet_step.py`",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
