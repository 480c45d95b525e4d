"""Benchmark ``abnet.qp.solve_qp`` against qpth, proxsuite, qpax and cvxpylayers on CBF QPs.

Usage::

    .venv/bin/python benchmarks/qp.py            # full run, writes benchmarks/results/qp.md
    .venv/bin/python benchmarks/qp.py --quick    # small run (printed only unless --out given)
    .venv/bin/python benchmarks/qp.py --ms 2 --batches 1 1024   # any partial run: printed only
    .venv/bin/python benchmarks/qp.py --peers-python /tmp/qp-peers/bin/python  # with JAX peers

QPs have q = 2 controls and m CBF-like rows with a nonempty feasible set that is often active
(the same construction as tests/qp/qp_problems.py). Everything runs on CPU in float64 (qpth's
default). Every repeat calls each solver once, in turn (interleaved); times are medians over
repeats, in milliseconds, and ratios come with their spread over repeats; "fwd+bwd"
backpropagates a random linear loss of u to F, A and b. Errors are max |u - u_quadprog| over
the batch.

qpax and cvxpylayers (its JAX interface) need numpy >= 2 and qpth needs numpy < 2, so the two
JAX peers run in their own virtual environment, in a worker process started from here
(``benchmarks/qp_jax_peers.py``, which says how to build that environment and what exactly
each peer computes). The worker receives the same problems, runs XLA with one intra-op
thread (not pinned to a core, like this process), takes part in the same interleaved repeats
and times each of its calls itself (the pipe round trip is not counted); the run ends with
each peer's CPU time / wall time (at most ~1 when single-threaded). ``--peers-python`` names
that environment's interpreter (default: ``$ABNET_QP_PEERS_PYTHON``, else this interpreter if
it can import jax). A peer that cannot be imported is skipped with a one-line install hint.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from functools import partial
from pathlib import Path

import numpy as np
import torch

from abnet.qp import solve_qp

f64 = torch.float64
PAUSE = 0.05  # seconds between repeats (see interleaved)
WARM_BLOCK = 0.02  # seconds of back-to-back calls per solver and repeat (see interleaved)
WORKER = Path(__file__).with_name("qp_jax_peers.py")
JAX_PEERS = ("qpax", "qpax-tight", "cvxpylayers")


def cbf_batch(n: int, m: int, seed: int, q: int = 2):
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(n, q, q, generator=g, dtype=f64))
    eig = torch.exp(torch.rand(n, q, generator=g, dtype=f64) * np.log(10.0))
    H = Q @ torch.diag_embed(eig) @ Q.mT
    A = torch.randn(n, m, q, generator=g, dtype=f64)
    u_f = torch.randn(n, q, generator=g, dtype=f64)
    b = (A @ u_f[..., None])[..., 0] + torch.rand(n, m, generator=g, dtype=f64)
    F = -(H @ (3 * torch.randn(n, q, generator=g, dtype=f64))[..., None])[..., 0]
    return H, F, A, b


def reference(H, F, A, b) -> np.ndarray:
    import quadprog

    rows = zip(H.numpy(), F.numpy(), A.numpy(), b.numpy(), strict=True)
    return np.stack([quadprog.solve_qp(h, -f, -a.T, -bb)[0] for h, f, a, bb in rows])


def solvers():
    out = {
        "explicit": lambda H, F, A, b: solve_qp(H, F, A, b, method="explicit"),
        "general": lambda H, F, A, b: solve_qp(H, F, A, b, method="general"),
    }
    try:
        from qpth.qp import QPFunction

        empty = torch.empty(0, dtype=f64)
        out["qpth"] = lambda H, F, A, b: QPFunction(verbose=-1)(H, F, A, b, empty, empty)
    except ImportError:
        print("qpth not importable: pip install qpth")
    try:
        from proxsuite.torch.qplayer import QPFunction as ProxQP

        empty = torch.empty(0, dtype=f64)

        def prox(H, F, A, b):
            lower = torch.full_like(b, -1e20)
            return ProxQP()(H, F, empty, empty, A, lower, b)[0]

        out["proxsuite"] = prox
    except ImportError:
        print("proxsuite.torch.qplayer not importable: pip install proxsuite")
    return out


class JaxPeers:
    """The JAX peers' worker (``benchmarks/qp_jax_peers.py``) running under ``python``."""

    def __init__(self, python: str, only: list[str] | None = None):
        self.proc = subprocess.Popen(
            [python, str(WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        self.tmp = tempfile.TemporaryDirectory()
        hello = self._read()
        for name, hint in hello["missing"].items():
            print(f"{name} not importable in {python}: {hint}")
        self.names = [k for k in hello["ready"] if only is None or k in only]
        self.wall = dict.fromkeys(self.names, 0.0)
        self.cpu = dict.fromkeys(self.names, 0.0)

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{WORKER.name} exited (code {self.proc.wait()})")
        return json.loads(line)

    def ask(self, **msg) -> dict:
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def load(self, H, F, A, b, c) -> list[str]:
        """Send one cell's problems; returns the peers that run on it."""
        path = Path(self.tmp.name) / "cell.npz"
        np.savez(path, **{k: t.numpy() for k, t in zip("HFAbc", (H, F, A, b, c), strict=True)})
        return self.ask(cmd="load", path=str(path), names=self.names)["loaded"]

    def solve(self, name: str) -> np.ndarray:
        path = Path(self.tmp.name) / "u.npy"
        self.ask(cmd="solve", name=name, out=str(path))
        return np.load(path)

    def timer(self, name: str, mode: str):
        """A call that runs one timed call in the worker and returns the seconds it measured."""

        def call():
            times = self.ask(cmd="time", name=name, mode=mode)
            self.wall[name] += times["s"]
            self.cpu[name] += times["cpu"]
            return times["s"]

        return call

    def threads_note(self) -> str:
        """Process CPU time / wall time of each peer's timed calls (~1: one thread)."""
        ratios = ", ".join(
            f"{k} {self.cpu[k] / self.wall[k]:.2f}" for k in self.names if self.wall[k] > 0
        )
        return f"JAX peers' CPU time / wall time over their timed calls: {ratios}"

    def close(self):
        if self.proc.poll() is None:  # still running (not after a crash)
            self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.proc.stdin.close()
        self.proc.wait()
        self.tmp.cleanup()


def jax_peers(python: str | None, only: list[str] | None = None) -> JaxPeers | None:
    """Start the JAX peers' worker, or print why they are skipped and return None."""
    python = python or os.environ.get("ABNET_QP_PEERS_PYTHON")
    if python is None:
        try:
            import jax  # noqa: F401

            python = sys.executable
        except ImportError:
            for name in ("qpax", "cvxpylayers"):
                print(
                    f"{name} not importable: pip install {name} (needs numpy >= 2: in its own "
                    f"venv, then --peers-python, see {WORKER.name})"
                )
            return None
    return JaxPeers(python, only)


def interleaved(fns: dict, repeats: int, warm_block: float = WARM_BLOCK) -> tuple[dict, dict]:
    """Seconds per call, ``({name: [repeats]}, {name: [repeats]})``: cold and warm calls.

    Every repeat runs every solver in turn: first one call timed alone ("cold": it follows
    the pause or another solver's calls, so its caches hold the other solver's data), then a
    block of back-to-back calls timed together ("warm", seconds per call; as timeit or
    ``torch.utils.benchmark`` time a call, and as a training loop calls it). Block sizes are
    fixed at the warm-up, per solver, to span about ``warm_block`` seconds (at least one call).
    Interleaving exposes all solvers to the same host load, so the per-repeat ratios are
    comparable; the order rotates between repeats. Each repeat ends with an untimed pause of
    ``PAUSE`` seconds: proxsuite's calls leave threads spinning for a while after they return,
    which slowed whichever call came next by up to 5x on a 2-core machine. A call that returns
    a number (a worker's call timed in the worker) counts that number of seconds instead of
    its wall time here.
    """

    def timed(fn) -> float:
        start = time.perf_counter()
        own = fn()
        elapsed = time.perf_counter() - start
        return elapsed if own is None else own

    block = {}
    for name, fn in fns.items():
        fn()  # warm-up
        block[name] = max(1, min(100, round(warm_block / max(timed(fn), 1e-6))))
    cold = {name: [] for name in fns}
    warm = {name: [] for name in fns}
    names = list(fns)
    for i in range(repeats):
        # the order rotates: the call after the pause is each solver's in turn
        for name in names[i % len(names):] + names[: i % len(names)]:
            cold[name].append(timed(fns[name]))
            warm[name].append(sum(timed(fns[name]) for _ in range(block[name])) / block[name])
        time.sleep(PAUSE)
    return cold, warm


def deviation(u: np.ndarray, ref: np.ndarray) -> tuple[float, int]:
    """Max |u - ref| over the batch, and how many solutions are farther than 1e-3."""
    dev = np.abs(u - ref).max(-1)
    return float(dev.max()), int((dev > 1e-3).sum())


def forward(solve, H, F, A, b):
    with torch.no_grad():
        solve(H, F, A, b)


def forward_backward(solve, H, F, A, b, c):
    leaves = [t.clone().requires_grad_() for t in (F, A, b)]
    u = solve(H, *leaves)
    (u * c).sum().backward()


def summary(raw: dict) -> tuple[dict, dict]:
    """Median milliseconds per solver, and the min-max over repeats of its ratio to explicit."""
    med = {k: 1e3 * statistics.median(v) for k, v in raw.items()}
    spread = {
        k: (min(r), max(r))
        for k, v in raw.items()
        for r in [[t / e for t, e in zip(v, raw["explicit"], strict=True)]]
    }
    return med, spread


def run(ms, batches, repeats, peers: JaxPeers | None = None):
    methods = solvers()
    names = list(methods) + (peers.names if peers else [])
    time_rows, err_rows = [], []
    for m in ms:
        for n in batches:
            H, F, A, b = cbf_batch(n, m, seed=1000 * m + n)
            c = torch.randn(n, 2, generator=torch.Generator().manual_seed(0), dtype=f64)
            ref = reference(H, F, A, b)
            remote = peers.load(H, F, A, b, c) if peers else []
            errs, far = {}, {}
            for name, solve in methods.items():
                with torch.no_grad():
                    u = solve(H, F, A, b).numpy()
                errs[name], far[name] = deviation(u, ref)
            for name in remote:
                errs[name], far[name] = deviation(peers.solve(name), ref)
            for mode, call in (("fwd", forward), ("fwd+bwd", forward_backward)):
                args = (H, F, A, b) if mode == "fwd" else (H, F, A, b, c)
                fns = {k: partial(call, s, *args) for k, s in methods.items()}
                fns |= {k: peers.timer(k, mode) for k in remote}
                cold, warm = interleaved(fns, repeats)
                time_rows.append((m, n, mode, *summary(warm), *summary(cold)))
            err_rows.append((m, n, errs, far))
            for kind, at in (("warm", 3), ("cold", 5)):
                med, spread = time_rows[-1][at], time_rows[-1][at + 1]
                print(
                    f"m={m} batch={n} fwd+bwd {kind}: "
                    + ", ".join(f"{k} {v:.2f} ms" for k, v in med.items())
                    + "".join(
                        f"; {k}/explicit {med[k] / med['explicit']:.1f}x "
                        f"(per repeat {spread[k][0]:.1f}x-{spread[k][1]:.1f}x)"
                        for k in med if k not in ("explicit", "general")
                    )
                )
    return names, time_rows, err_rows


def compiled_cost(m: int = 2, n: int = 1024, repeats: int = 11) -> str:
    """What ``torch.compile(fullgraph=True)`` of ``solve_qp`` fwd+bwd costs and buys (one cell)."""
    H, F, A, b = cbf_batch(n, m, seed=1000 * m + n)
    c = torch.randn(n, 2, generator=torch.Generator().manual_seed(0), dtype=f64)
    eager = partial(solve_qp, method="explicit")
    compiled = torch.compile(eager, fullgraph=True, backend="aot_eager")
    start = time.perf_counter()
    forward_backward(compiled, H, F, A, b, c)  # trace (forward and backward graphs)
    first = time.perf_counter() - start
    fns = {k: partial(forward_backward, s, H, F, A, b, c) for k, s in
           (("eager", eager), ("compiled", compiled))}
    med = {k: 1e3 * statistics.median(v) for k, v in interleaved(fns, repeats)[1].items()}
    return (
        f"torch.compile(solve_qp, fullgraph=True, backend='aot_eager'), explicit, m = {m}, "
        f"batch {n}, fwd+bwd: first call (tracing) {first:.0f} s; then {med['compiled']:.2f} ms "
        f"vs eager {med['eager']:.2f} ms (warm calls, interleaved, median of {repeats}; the "
        f"traced graph solves every fallback for the whole batch, see "
        f"abnet.qp._solve._solve_traced)"
    )


def table(names, time_rows, err_rows) -> str:
    others = [n for n in names if n not in ("explicit", "general")]
    head = ["m", "batch", "mode"] + [f"{n} [ms]" for n in names] + [f"{n}/explicit" for n in others]
    lines = []
    for title, at in (("Warm: back-to-back calls, ms per call", 3),
                      ("Cold: the first call after the other solvers' calls", 5)):
        lines += [f"{title}:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for row in time_rows:
            m, n, mode, t, spread = *row[:3], row[at], row[at + 1]
            # a peer skipped on a cell (cvxpylayers above its batch limit) shows "-"
            cells = [str(m), str(n), mode] + [f"{t[k]:.2f}" if k in t else "-" for k in names]
            cells += [
                f"{t[k] / t['explicit']:.1f}x ({spread[k][0]:.1f}-{spread[k][1]:.1f})"
                if k in t else "-"
                for k in others
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    head = ["m", "batch"] + [f"{n} max err" for n in names] + [f"{n} #>1e-3" for n in names]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, n, errs, far in err_rows:
        cells = [str(m), str(n)] + [f"{errs[k]:.1e}" if k in errs else "-" for k in names]
        cells += [str(far[k]) if k in far else "-" for k in names]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="m in {2, 4}, batch in {1, 64, 1024}")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None, help="markdown file for the table")
    parser.add_argument(
        "--peers-python", default=None,
        help="interpreter of the venv with qpax and cvxpylayers (see qp_jax_peers.py); default "
        "$ABNET_QP_PEERS_PYTHON, else this one if it can import jax",
    )
    parser.add_argument(
        "--jax-peers", nargs="*", choices=JAX_PEERS, default=None,
        help="which JAX peers to run (default: all; the flag alone: none)",
    )
    parser.add_argument(
        "--ms", type=int, nargs="+", default=None, help="row counts m (overrides the mode's)"
    )
    parser.add_argument(
        "--batches", type=int, nargs="+", default=None, help="batch sizes (overrides the mode's)"
    )
    parser.add_argument(
        "--compile", action="store_true",
        help="also time torch.compile(fullgraph=True) of solve_qp (tracing takes minutes)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    if args.quick:
        ms, batches, repeats = (2, 4), (1, 64, 1024), args.repeats or 3
    else:
        ms, batches, repeats = (1, 2, 4, 8), (1, 64, 1024, 6400), args.repeats or 11
    ms, batches = args.ms or ms, args.batches or batches
    # the results file is the full default run's; a partial run prints only (unless --out)
    partial = args.quick or args.ms or args.batches or args.jax_peers is not None
    out = args.out or (None if partial else Path(__file__).parent / "results" / "qp.md")
    peers = None if args.jax_peers == [] else jax_peers(args.peers_python, args.jax_peers)
    try:
        names, time_rows, err_rows = run(ms, batches, repeats, peers)
    finally:
        if peers is not None:
            peers.close()
    text = table(names, time_rows, err_rows)
    if peers is not None:
        text += "\n\n" + peers.threads_note()
    if args.compile:
        text += "\n\n" + compiled_cost(repeats=repeats)
    header = (
        f"# abnet.qp benchmark (CBF-shaped QPs, q = 2, CPU float64)\n\n"
        f"`{' '.join(['benchmarks/qp.py'] + sys.argv[1:])}` — "
        f"{time.strftime('%Y-%m-%d %H:%M')}, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}, {args.threads} thread(s), "
        f"median of {repeats} repeats, solvers interleaved within each repeat, each with one "
        f"cold call and a ~{1e3 * WARM_BLOCK:.0f} ms block of warm back-to-back calls (ratio "
        f"columns: ratio of the medians, in brackets the min-max of the per-repeat ratios); "
        f"load average at the end "
        f"{' / '.join(f'{v:.2f}' for v in os.getloadavg())} (above ~1 means other processes "
        f"shared the cores and absolute times are noisy; ratios from one row are more "
        f"stable).\n"
        f"Errors: max |u - u_quadprog| over the batch; #>1e-3 counts solutions farther than "
        f"1e-3 from quadprog. qpax (defaults: solver_tol 1e-5, max_iter 30), qpax-tight "
        f"(solver_tol 1e-10, max_iter 100) and cvxpylayers (JAX, DIFFCP; skipped above batch "
        f"1024, '-') run in their own venv's worker process (benchmarks/qp_jax_peers.py), "
        f"interleaved with the others, each call timed in the worker.\n\n"
    )
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(header + text + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
