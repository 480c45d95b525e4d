"""Batch-1 speed where a controller meets the safety layer: the QP layer and ``control()``.

Usage::

    .venv/bin/python benchmarks/batch1.py                         # QP table, then control()
    .venv/bin/python benchmarks/batch1.py --peers-python /tmp/qp-peers/bin/python  # + qpax
    .venv/bin/python benchmarks/batch1.py --baseline REV --checkpoint DIR
    .venv/bin/python benchmarks/batch1.py --skip-qp --other /tmp/abnet-base/src  # a tree

Part 1, ``solve_qp`` forward + backward (the call of ``benchmarks/qp.py``: CBF-shaped QPs,
q = 2, float64, 1 thread, gradients to F, A, b) at batch 1, 8, 64 and 1024, m = 1, 2, 4,
side by side in the interleaved repeats of ``qp.py``:

* ``general``: solve_qp's general path (``abnet.qp._solve._solve_qp``: ``check_inputs``, the
  ``Problem`` record, ``ExplicitQP`` around the compiled kernels), which every call took
  before the small-problem path;
* ``node``: the small-problem path through its Python autograd node
  (``abnet.qp._fast.solve_in_python``: the shape checks in Python, one C call forward by
  ctypes, one backward), which ``solve_qp`` took before the C++ operator;
* ``fast``: ``solve_qp`` as called, i.e. its small-problem path through the C++ operator
  (``abnet/qp/_op.py``: the checks, the C call and the autograd node in C++);
* ``harness``: the same timed harness around ``u = F * 1`` (three input copies, a loss, the
  autograd engine): the part of every number that is not the solver;
* ``qpax`` (with ``--peers-python``, as in ``qp.py``): jit-compiled ``value_and_grad`` of
  qpax at its defaults, timed inside its worker.

The columns of abnet are checked against each other (same u and gradients to 1e-12) before
timing, and ``--check`` compares ``fast`` against quadprog on 6400 problems per m (the
accuracy table of ``qp.py``). Warm: seconds per call in a block of back-to-back calls; cold:
one call right after a 50 ms sleep.

Part 2, ``TrainedPolicy.control(state, goal)`` of a robot2d ABNet-10 at batch 1 (float64
states in, the policy's float32 inside), before and after: the baseline source tree
(``git archive BASELINE src``, by default the last commit before the batch-1 paths, or the
``src`` folder given by ``--other``, e.g. of a ``git worktree`` of another branch) and this
tree, each in its own worker process on the same checkpoint and states, timed in alternating
blocks of ``BLOCK`` calls. Without ``--checkpoint`` one is trained first (``abnet train
robot2d --model abnet --heads 10 --trajectories 10 --epochs 5``, a few seconds), as
``latency.py`` does. The workers also report the controls' largest difference.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))

from abnet.qp import solve_qp  # noqa: E402
from abnet.qp._fast import solve_in_python  # noqa: E402
from abnet.qp._op import operator  # noqa: E402
from abnet.qp._solve import _solve_qp  # noqa: E402
from qp import (  # noqa: E402
    cbf_batch,
    deviation,
    forward_backward,
    interleaved,
    jax_peers,
    reference,
)

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "1ea07c2"  # the last commit before the batch-1 paths
BLOCK = 100  # control() calls per worker turn
f64 = torch.float64


def general(H, F, A, b):
    return _solve_qp(H, F, A, b, "explicit", "relax", False)


def fast(H, F, A, b):
    return solve_qp(H, F, A, b, method="explicit")


def node(H, F, A, b):
    return solve_in_python(H, F, A, b, "explicit", "relax")


def harness(H, F, A, b):
    return F * 1.0


def _same(H, F, A, b, c) -> float:
    """Largest difference of u and the gradients between the general path and the fast path
    (either way: through the C++ operator and through the Python node)."""
    out = []
    for solve in (general, fast, node):
        leaves = [t.clone().requires_grad_() for t in (F, A, b)]
        u = solve(H, *leaves)
        (u * c).sum().backward()
        out.append([u.detach()] + [t.grad for t in leaves])
    return max(float((x - y).abs().max()) for other in out[1:]
               for x, y in zip(out[0], other, strict=True))


def qp_table(batches, ms, repeats, peers, check):
    rows = []
    for m in ms:
        for n in batches:
            H, F, A, b = cbf_batch(n, m, seed=1000 * m + n)
            c = torch.randn(n, 2, generator=torch.Generator().manual_seed(n), dtype=f64)
            diff = _same(H, F, A, b, c)
            if diff > 1e-12:
                raise SystemExit(f"general and fast paths differ by {diff:.1e} (m {m}, n {n})")
            fns = {name: (lambda s=s, p=(H, F, A, b, c): forward_backward(s, *p))
                   for name, s in (("general", general), ("node", node), ("fast", fast),
                                   ("harness", harness))}
            if peers is not None and "qpax" in peers.load(H, F, A, b, c):
                fns["qpax"] = peers.timer("qpax", "fwd+bwd")
            cold, warm = interleaved(fns, repeats)
            # cold: one call after a 50 ms sleep (interleaved() pauses less between repeats)
            for _ in range(repeats):
                for name in ("general", "node", "fast"):
                    time.sleep(0.05)
                    start = time.perf_counter()
                    fns[name]()
                    cold[name].append(time.perf_counter() - start)
            med = {k: 1e3 * statistics.median(v) for k, v in warm.items()}
            cold_ms = {k: 1e3 * statistics.median(cold[k][repeats:])
                       for k in ("general", "node", "fast")}
            ratio = [g / f for g, f in zip(warm["node"], warm["fast"], strict=True)]
            peer = ([p / f for p, f in zip(warm["qpax"], warm["fast"], strict=True)]
                    if "qpax" in warm else None)
            rows.append((m, n, med, cold_ms, min(ratio), max(ratio), peer))
            print(f"m {m} batch {n:4d}: general {med['general']:.3f} ms, node "
                  f"{med['node']:.3f} ms, fast {med['fast']:.3f} ms "
                  f"({med['node'] / med['fast']:.2f}x), harness {med['harness']:.3f} ms"
                  + (f", qpax {med['qpax']:.3f} ms" if "qpax" in med else "")
                  + f"; cold general {cold_ms['general']:.3f} / node {cold_ms['node']:.3f} / "
                  f"fast {cold_ms['fast']:.3f} ms", flush=True)
    lines = ["| m | batch | general [ms] | Python node [ms] | fast [ms] | node / fast (per "
             "repeat) | harness alone [ms] | fast - harness [ms] | qpax [ms] | qpax / fast "
             "(per repeat) | cold general / node / fast [ms] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, n, med, cold_ms, lo, hi, peer in rows:
        qpax = f"{med['qpax']:.3f}" if "qpax" in med else "—"
        vs = (f"{med['qpax'] / med['fast']:.2f}x ({min(peer):.2f}-{max(peer):.2f})"
              if peer else "—")
        lines.append(
            f"| {m} | {n} | {med['general']:.3f} | {med['node']:.3f} | {med['fast']:.3f} | "
            f"{med['node'] / med['fast']:.2f}x ({lo:.2f}-{hi:.2f}) | {med['harness']:.3f} | "
            f"{med['fast'] - med['harness']:.3f} | {qpax} | {vs} | {cold_ms['general']:.3f} / "
            f"{cold_ms['node']:.3f} / {cold_ms['fast']:.3f} |")
    if check:
        lines += ["", "Accuracy of the fast path against quadprog (6400 problems per m):"]
        for m in ms:
            H, F, A, b = cbf_batch(6400, m, seed=77 + m)
            with torch.no_grad():
                u = fast(H, F, A, b).numpy()
            worst, off = deviation(u, reference(H, F, A, b))
            lines.append(f"m = {m}: max |u - quadprog| {worst:.1e}, {off} off by > 1e-3")
    return "\n".join(lines)


def cold_causes(m: int = 2, calls: int = 40, rounds: int = 3) -> str:
    """What makes a batch-1 fwd+bwd cold: the median call after each kind of pause (ms).

    If a call after a 50 ms busy loop (the core kept running) costs as much as one after a
    50 ms sleep while a call after sweeping 32 MB through the caches costs little more than a
    warm one, the penalty grows with the time since the last call, not with what left the
    caches.
    """
    H, F, A, b = cbf_batch(1, m, seed=3)
    c = torch.randn(1, 2, generator=torch.Generator().manual_seed(3), dtype=f64)
    big = torch.zeros(4 * 1024 * 1024)  # 16 MB of float32, read and written: 32 MB of traffic

    def spin(seconds):
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass

    pauses = {"none (warm)": lambda: None, "sleep 1 ms": lambda: time.sleep(0.001),
              "sleep 5 ms": lambda: time.sleep(0.005), "sleep 50 ms": lambda: time.sleep(0.05),
              "busy loop 50 ms": lambda: spin(0.05), "sweep 32 MB": lambda: big.add_(1.0)}
    for _ in range(500):
        forward_backward(fast, H, F, A, b, c)
    got: dict[str, list[float]] = {name: [] for name in pauses}
    for _ in range(rounds):
        for name, pause in pauses.items():
            times = []
            for _ in range(calls):
                pause()
                start = time.perf_counter()
                forward_backward(fast, H, F, A, b, c)
                times.append(time.perf_counter() - start)
            got[name].append(1e3 * statistics.median(times))
    lines = [f"Batch-1 fwd+bwd after a pause, m = {m} (median of {calls} calls per round, ms):",
             "", "| pause before each call | " + " | ".join(f"round {k + 1}"
                                                          for k in range(rounds)) + " |",
             "|---|" + "---|" * rounds]
    lines += [f"| {name} | " + " | ".join(f"{t:.3f}" for t in v) + " |"
              for name, v in got.items()]
    return "\n".join(lines)


class _Identity(torch.autograd.Function):
    """``u = F * 1`` as a Python autograd node: what any such node costs around its kernel."""

    @staticmethod
    def forward(ctx, F, A, b):
        return F * 1.0

    @staticmethod
    def backward(ctx, grad):
        return grad, None, None


def breakdown(m: int, calls: int = 3000) -> str:
    """Where a batch-1 fwd+bwd of the fast path goes: its pieces timed one by one (p10, µs)."""
    H, F, A, b = cbf_batch(1, m, seed=5)
    c = torch.randn(1, 2, generator=torch.Generator().manual_seed(5), dtype=f64)
    leaves = [t.clone().requires_grad_() for t in (F, A, b)]

    def plain(fn):
        def run():
            u = fn(H, *leaves)
            u.backward(c)
        return run

    def no_grad(solve):
        def run():
            with torch.no_grad():
                solve(H, F, A, b)
        return run

    pieces = {
        "harness of the fwd+bwd table (clones, u = F * 1, loss, backward)":
            lambda: forward_backward(harness, H, F, A, b, c),
        "fast path, whole fwd+bwd of the table": lambda: forward_backward(fast, H, F, A, b, c),
        "fast path forward, no gradient (checks + C call + output)": no_grad(fast),
        "fast path forward, building its autograd node": lambda: fast(H, *leaves),
        "fast path forward + backward(c) into 3 leaves": plain(fast),
        "Python node, whole fwd+bwd of the table": lambda: forward_backward(node, H, F, A, b,
                                                                            c),
        "Python node forward, no gradient": no_grad(node),
        "Python node forward, building its autograd node": lambda: node(H, *leaves),
        "Python node forward + backward(c) into 3 leaves": plain(node),
        "u = F * 1, backward(c) (the engine's floor)": plain(lambda H, F, A, b: F * 1.0),
        "a Python autograd node around F * 1, backward(c)": plain(
            lambda H, F, A, b: _Identity.apply(F, A, b)),
    }
    lines = [f"Batch-1 pieces, m = {m} (p10 of {calls} calls, µs):", "", "| piece | µs |",
             "|---|---|"]
    for name, fn in pieces.items():
        for _ in range(200):
            fn()
        times = []
        for _ in range(calls):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        lines.append(f"| {name} | {1e6 * float(np.percentile(times, 10)):.1f} |")
    return "\n".join(lines)


WORKER = r"""
import json, sys, time, warnings
import torch
warnings.filterwarnings("ignore")
torch.set_num_threads(1)
from abnet.train import load_policy
trained = load_policy(sys.argv[1])
env = trained.task.make_env()
gen = torch.Generator().manual_seed(0)
n = 64  # states around the obstacle (40, 15, r = 6), goals in the task's range
x = torch.stack([40 + 16 * torch.rand(n, generator=gen, dtype=torch.float64) - 8,
                 15 + 16 * torch.rand(n, generator=gen, dtype=torch.float64) - 8,
                 torch.rand(n, generator=gen, dtype=torch.float64) - 0.5,
                 1 + 2 * torch.rand(n, generator=gen, dtype=torch.float64)], -1)
goal = 20 * torch.rand(n, 1, generator=gen, dtype=torch.float64) - 10
pairs = [(x[i:i + 1].clone(), goal[i:i + 1].clone()) for i in range(n)]
u = torch.cat([trained.control(s, g) for s, g in pairs]).double()
print(json.dumps({"u": u.tolist()}), flush=True)
for line in sys.stdin:
    k = int(line)
    times = []
    for i in range(k):
        s, g = pairs[i % n]
        start = time.perf_counter()
        trained.control(s, g)
        times.append(time.perf_counter() - start)
    print(json.dumps(times), flush=True)
"""


def control_table(checkpoint: Path, baseline_src: Path, rounds: int) -> str:
    def start(src: Path) -> subprocess.Popen:
        env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
        return subprocess.Popen([sys.executable, "-c", WORKER, str(checkpoint)], env=env,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    workers = {"before": start(baseline_src), "after": start(ROOT / "src")}
    u = {k: np.array(json.loads(w.stdout.readline())["u"]) for k, w in workers.items()}
    diff = float(np.abs(u["before"] - u["after"]).max())
    times: dict[str, list[float]] = {k: [] for k in workers}
    for w in workers.values():  # warm-up
        w.stdin.write("300\n")
        w.stdin.flush()
        json.loads(w.stdout.readline())
    for i in range(rounds):
        for k in (list(workers) if i % 2 == 0 else list(workers)[::-1]):
            workers[k].stdin.write(f"{BLOCK}\n")
            workers[k].stdin.flush()
            times[k] += json.loads(workers[k].stdout.readline())
    for w in workers.values():
        w.stdin.close()
        w.wait()
    p = {k: {q: 1e3 * float(np.percentile(v, q)) for q in (10, 50, 90)}
         for k, v in times.items()}
    lines = ["| code | p10 [ms] | p50 [ms] | p90 [ms] |", "|---|---|---|---|"]
    lines += [f"| {k} | {v[10]:.3f} | {v[50]:.3f} | {v[90]:.3f} |" for k, v in p.items()]
    lines += ["", f"before / after at the median: {p['before'][50] / p['after'][50]:.2f}x "
              f"(p10 {p['before'][10] / p['after'][10]:.2f}x, p90 "
              f"{p['before'][90] / p['after'][90]:.2f}x; after / before at the median "
              f"{p['after'][50] / p['before'][50]:.3f}) over {rounds * BLOCK} calls each; "
              f"largest difference of the 64 controls (float32 policy): {diff:.1e}"]
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 1024],
                        help="QP batch sizes")
    parser.add_argument("--ms", type=int, nargs="+", default=[1, 2, 4], help="QP row counts")
    parser.add_argument("--repeats", type=int, default=15, help="interleaved QP repeats")
    parser.add_argument("--peers-python", default=None,
                        help="python of the JAX peers' venv (qpax; see qp_jax_peers.py)")
    parser.add_argument("--check", action="store_true",
                        help="also compare the fast path against quadprog (needs quadprog)")
    parser.add_argument("--baseline", default=BASELINE,
                        help="git revision of the 'before' control() column")
    parser.add_argument("--other", type=Path, default=None,
                        help="the 'before' column's src folder (the one holding abnet/) "
                        "instead of --baseline's revision")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a robot2d checkpoint for control() (default: train one)")
    parser.add_argument("--rounds", type=int, default=20, help="control() blocks per worker")
    parser.add_argument("--skip-qp", action="store_true", help="only the control() table")
    parser.add_argument("--skip-control", action="store_true", help="only the QP table")
    parser.add_argument("--breakdown", action="store_true",
                        help="also time the pieces of a batch-1 fwd+bwd (m = 1)")
    parser.add_argument("--cold-causes", action="store_true",
                        help="also time a batch-1 fwd+bwd after pauses of each kind")
    args = parser.parse_args()
    torch.set_num_threads(1)
    header = (f"`benchmarks/batch1.py {' '.join(sys.argv[1:])}` — "
              f"{time.strftime('%Y-%m-%d %H:%M')}, torch {torch.__version__}, 1 thread")
    print(header)
    if args.breakdown:
        print(breakdown(1))
    if args.cold_causes:
        print(cold_causes())
    if not args.skip_qp:
        if operator() is None:
            raise SystemExit("the C++ operator of solve_qp could not be built here")
        peers = None if args.peers_python is None else jax_peers(args.peers_python, ["qpax"])
        try:
            print(qp_table(args.batches, args.ms, args.repeats, peers, args.check))
        finally:
            if peers is not None:
                print(peers.threads_note())
                peers.close()
    if not args.skip_control:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            if args.other is not None:
                before = args.other.resolve()
                if not (before / "abnet" / "__init__.py").is_file():
                    raise SystemExit(f"--other {args.other}: no abnet package there")
            else:
                archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline,
                                          "src"], check=True, capture_output=True).stdout
                (tmp / "src.tar").write_bytes(archive)
                with tarfile.open(tmp / "src.tar") as tar:
                    tar.extractall(tmp / "baseline", filter="data")
                before = tmp / "baseline" / "src"
            print(f"before: {before}, after: {ROOT / 'src'}")
            ckpt = args.checkpoint
            if ckpt is None:
                # trained by the baseline tree: a newer tree reads older checkpoints, not the
                # other way round (a checkpoint records every model option of its version)
                ckpt = tmp / "abnet10"
                env = {**os.environ, "PYTHONPATH": str(before)}
                subprocess.run([sys.executable, "-m", "abnet", "train", "robot2d", "--model",
                                "abnet", "--heads", "10", "--trajectories", "10", "--epochs", "5",
                                "--out", str(ckpt), "--no-progress"], check=True, env=env,
                               stdout=subprocess.DEVNULL)
            print("\nTrainedPolicy.control, robot2d ABNet-10, batch 1:")
            print(control_table(ckpt, before, args.rounds))
    print(f"load average at the end: {' / '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
