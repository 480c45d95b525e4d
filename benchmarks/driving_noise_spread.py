"""How much of a driving model's control "uncertainty" is image noise, how much scenarios?

Usage::

    .venv/bin/python benchmarks/driving_noise_spread.py CHECKPOINT [CHECKPOINT ...]
        [--scenarios 10] [--repeats 10] [--noise 0 0.5] [--seed 1] [--noise-draws shared]

``CHECKPOINT`` is a driving model folder (e.g. ``DIR/models/bnet`` of ``abnet reproduce
driving``). The paper's u_i UNCERTAINTY (Appendix B) is the standard deviation of u_i(t) over
the N test runs, averaged over time. Our test runs differ in their scenario (where the parked
car is, where the ego starts, the road and its look) as well as in their image noise, so that
number mixes how differently the model drives different scenarios with how much the noise
moves it. This script draws ``--scenarios`` scenarios and runs each ``--repeats`` times with
independent image noise (``closed_loop_driving(..., repeats=R)``), and prints for every noise
level:

- the noise-induced spread (:func:`abnet.eval.noise_spread`): the std of u_i(t) over the copies
  of one scenario, averaged over time and scenarios (0 without noise: the runs are
  deterministic); ``abnet reproduce driving`` measures it at Table 4's noise
  (``DrivingPlan.spread``);
- the paper's metric over all ``scenarios x repeats`` runs.
"""

from __future__ import annotations

import argparse

import torch

from abnet.checkpoint import load_driving_model
from abnet.eval import control_uncertainty, noise_spread
from abnet.eval._driving import closed_loop_driving


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--scenarios", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.5])
    parser.add_argument("--seed", type=int, default=1, help="scenario seed (Table 3: 1)")
    parser.add_argument("--noise-draws", choices=("shared", "per-member"), default="shared",
                        help="one noise draw per step for the whole model, or one per member")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    runs = args.scenarios * args.repeats
    print(f"{args.scenarios} scenarios (seed {args.seed}) x {args.repeats} noise draws each")
    print("| model | noise | noise-induced spread u1 / u2 | paper's metric u1 / u2 | crashes |")
    print("|---|---|---|---|---|")
    for path in args.checkpoints:
        model, _ = load_driving_model(path)
        for level in args.noise:
            res = closed_loop_driving(model, runs=runs, noise=level, seed=args.seed,
                                      repeats=args.repeats,
                                      shared_noise=args.noise_draws == "shared")
            within = noise_spread(res.controls, args.repeats).tolist()
            paper = control_uncertainty(res.controls).tolist()
            print(f"| {model.kind} | {level:g} | {within[0]:.3f} / {within[1]:.3f} | "
                  f"{paper[0]:.3f} / {paper[1]:.3f} | {res.metrics['crash_rate']:.0%} |")


if __name__ == "__main__":
    main()
