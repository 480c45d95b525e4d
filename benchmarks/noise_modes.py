"""Closed-loop metrics of trained robot models under the three input-noise settings.

Usage::

    .venv/bin/python benchmarks/noise_modes.py RUN_DIR --test-data PATH [--task robot2d]

``RUN_DIR`` is the output folder of ``abnet reproduce`` (its ``models/*`` checkpoints). Each
model is tested with 100 runs, noise 0.1, in three settings: uniform ±10% of the input
magnitude with one draw per member (the paper's text; the reproduce plans'
``noise_draws="per-member"``), the same with one shared draw per step (one sensor; the plans'
and ``abnet eval``'s default), and Gaussian std 0.1 on the normalised input per member (the
authors' code). Prints a markdown table of SAFETY, crash rate and the
control uncertainties.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SETTINGS = {
    "uniform, per member": ["--noise-draws", "per-member"],
    "uniform, shared": ["--noise-draws", "shared"],
    "gaussian, per member": ["--noise-mode", "gaussian", "--noise-draws", "per-member"],
}
ORDER = ("e2e", "e2es-mcd", "e2es-dr", "dfb", "bnet", "bnet-up", "abnet-10-sc", "abnet-10",
         "abnet-100")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--test-data", type=Path, default=None)
    parser.add_argument("--task", default="robot2d")
    parser.add_argument("--runs", type=int, default=100)
    args = parser.parse_args()
    models = [args.run_dir / "models" / m for m in ORDER if (args.run_dir / "models" / m).is_dir()]
    if not models:
        sys.exit(f"no models under {args.run_dir / 'models'}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for folder in models:
            cells = [folder.name]
            for name, extra in SETTINGS.items():
                out = Path(tmp) / f"{folder.name}-{len(cells)}.json"
                cmd = [sys.executable, "-m", "abnet", "eval", args.task, "--checkpoint",
                       str(folder), "--runs", str(args.runs), "--noise", "0.1", "--json",
                       str(out), *extra]
                if args.test_data is not None:
                    cmd += ["--test-data", str(args.test_data)]
                subprocess.run(cmd, check=True, capture_output=True)
                m = json.loads(out.read_text())
                cells.append(f"{m['safety']:.2f} / {100 * m['crash_rate']:.0f}% / "
                             f"{m['u1_uncertainty']:.4f} / {m['u2_uncertainty']:.4f}")
                print(folder.name, name, cells[-1], file=sys.stderr)
            rows.append(cells)
    print("| model | " + " | ".join(SETTINGS) + " |")
    print("|---|" + "---|" * len(SETTINGS))
    for cells in rows:
        print("| " + " | ".join(cells) + " |")
    print("\nEach cell: SAFETY / crash rate / u1 uncertainty / u2 uncertainty.")


if __name__ == "__main__":
    main()
