"""Time ``solve_qp`` of this tree against another source tree's, interleaved in one process.

Usage::

    git worktree add /tmp/abnet-base HEAD~3          # the version to compare against
    PYTHONPATH=src .venv/bin/python benchmarks/qp_versus.py --other /tmp/abnet-base/src

The other tree's ``abnet`` package is copied to a temporary folder as ``abnet_other`` and
imported beside this one, so both run on the same problems in the same process, in turn
(``interleaved`` of ``benchmarks/qp.py``: the same host load for both; the ratio is what to
read on a shared machine). Problems are those of ``benchmarks/qp.py`` (CBF-shaped, q = 2, CPU
float64); the default method is ``solve_qp``'s own (``auto``).
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import statistics
import sys
import tempfile
from functools import partial
from pathlib import Path

import torch

from abnet.qp import solve_qp

sys.path.insert(0, str(Path(__file__).parent))
from qp import cbf_batch, forward, forward_backward, interleaved  # noqa: E402


def other_solver(src: Path, folder: Path):
    """``solve_qp`` of the ``abnet`` package under ``src``, imported as ``abnet_other``."""
    shutil.copytree(src / "abnet", folder / "abnet_other")
    sys.path.insert(0, str(folder))
    return importlib.import_module("abnet_other.qp").solve_qp


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--other", type=Path, required=True,
                        help="the other tree's src folder (the one holding abnet/)")
    parser.add_argument("--ms", type=int, nargs="+", default=[1, 2, 4], help="row counts m")
    parser.add_argument("--batches", type=int, nargs="+", default=[1024], help="batch sizes")
    parser.add_argument("--repeats", type=int, default=21, help="interleaved repeats")
    parser.add_argument("--method", default="auto", help="solve_qp's method argument")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        other = other_solver(args.other, Path(tmp))
        solvers = {"this": partial(solve_qp, method=args.method),
                   "other": partial(other, method=args.method)}
        print(f"this tree: {Path(__file__).resolve().parents[1]}, other: {args.other}")
        for m in args.ms:
            for n in args.batches:
                H, F, A, b = cbf_batch(n, m, seed=1000 * m + n)
                c = torch.randn(n, 2, generator=torch.Generator().manual_seed(0),
                                dtype=torch.float64)
                modes = (("fwd", forward, ()), ("fwd+bwd", forward_backward, (c,)))
                for mode, call, extra in modes:
                    fns = {k: partial(call, s, H, F, A, b, *extra) for k, s in solvers.items()}
                    _, warm = interleaved(fns, args.repeats)
                    med = {k: 1e3 * statistics.median(v) for k, v in warm.items()}
                    ratios = [t / o for t, o in zip(warm["this"], warm["other"], strict=True)]
                    print(f"m={m} batch={n} {mode}: this {med['this']:.3f} ms, other "
                          f"{med['other']:.3f} ms, this/other {med['this'] / med['other']:.3f} "
                          f"(per repeat {min(ratios):.2f}-{max(ratios):.2f})")


if __name__ == "__main__":
    main()
