"""Which stress test shows what a barrier buys in ``abnet reproduce robot2d --quick``?

    python benchmarks/demo_stress.py runs/demo        # a finished reproduce run folder
    python benchmarks/demo_stress.py runs/demo --runs 100 --only "obstacle radius 6 -> 8"

With explored training data (``explore`` 0.1) the unconstrained E2E of the quick plan no
longer crashes at the nominal test (the paper's 10% uniform input noise, 100 runs toward the
test trajectory's destination), so the nominal table cannot show what the HOCBF does. This
script takes the nine trained models of a run folder (the checkpoints ``reproduce`` caches
there; nothing is trained) and tests each of them under every candidate setting below:
input noise beyond the paper's 10%, a destination outside the training range, a shifted
start, and an obstacle grown or moved. In the last two families the barrier models' QPs read
``b(x)`` of the changed environment (``task.hocbf(env)``), the way a deployed BarrierNet is
given its constraints; the baselines only have what they learned from the data. Each
setting's reference trajectory is the expert's own run in that setting (its labels give
the MSE; the crash, goal and uncertainty columns do not depend on them).

Printed per setting and model: crash and goal rates, u1 / u2 uncertainty (mean over the
labelled steps of the spread over runs), MSE and SAFETY (min b). ``--json FILE`` writes them.

Then the choice, by a rule fixed with the candidates: a setting qualifies when every
unconstrained baseline (E2E, E2Es-MCD, E2Es-DR: no QP at test time) crashes in at least
``MIN_BASELINE_CRASH`` of the runs, every barrier model (DFB, BNet, BNet-UP and the ABNets)
in none with the goal reached in at least ``MIN_GOAL`` of them, and each ABNet's u1 and u2
uncertainties are below BNet's. Among those, the one whose least-crashing baseline crashes
most (the clearest contrast); a tie goes to the earlier (milder) entry of the list.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from abnet.data import select_test_trajectory
from abnet.eval import InputNoise, evaluate
from abnet.experts import generate_dataset
from abnet.tasks import TABLE_ROWS, robot_task
from abnet.train import load_policy, load_test_set

# The candidates, fixed before any was measured: each family at two strengths (noise at
# three), each a plain change of one setting of the nominal test. ``noise``: the uniform
# input noise level (nominal 0.1); ``goal``: the destination offset dst (training draws
# dst in [-10, 10]); ``env``: Robot2D constructor settings of the test environment.
CANDIDATES: tuple[tuple[str, dict[str, Any]], ...] = (
    ("nominal", {}),
    ("noise 20%", {"noise": 0.2}),
    ("noise 30%", {"noise": 0.3}),
    ("noise 50%", {"noise": 0.5}),
    ("held-out destination dst = 15", {"goal": 15.0}),
    ("held-out destination dst = -15", {"goal": -15.0}),
    ("start y 15 -> 12", {"env": {"start": (5.0, 12.0, 0.0, 2.0)}}),
    ("start y 15 -> 18", {"env": {"start": (5.0, 18.0, 0.0, 2.0)}}),
    ("obstacle radius 6 -> 7", {"env": {"obstacles": ((40.0, 15.0, 7.0),)}}),
    ("obstacle radius 6 -> 8", {"env": {"obstacles": ((40.0, 15.0, 8.0),)}}),
    ("obstacle y 15 -> 13", {"env": {"obstacles": ((40.0, 13.0, 6.0),)}}),
    ("obstacle y 15 -> 17", {"env": {"obstacles": ((40.0, 17.0, 6.0),)}}),
)

BASELINES = ("E2E", "E2Es-MCD", "E2Es-DR")
BARRIER_MODELS = ("DFB", "BNet", "BNet-UP", "ABNet-10-sc", "ABNet-10", "ABNet-100")
ABNETS = ("ABNet-10-sc", "ABNet-10", "ABNet-100")
MIN_BASELINE_CRASH = 0.10
MIN_GOAL = 0.90


def qualifies(by_model: dict[str, dict[str, Any]]) -> tuple[bool, str]:
    """Whether one setting's measurements meet the rule above, and why not."""
    why = []
    for label in BASELINES:
        if by_model[label]["crash_rate"] < MIN_BASELINE_CRASH:
            why.append(f"{label} crash {by_model[label]['crash_rate']:.0%}")
    for label in BARRIER_MODELS:
        r = by_model[label]
        if r["crash_rate"] > 0 or r["goal_rate"] < MIN_GOAL:
            why.append(f"{label} crash {r['crash_rate']:.0%} goal {r['goal_rate']:.0%}")
    for label in ABNETS:
        for u in ("u1_uncertainty", "u2_uncertainty"):
            if not by_model[label][u] < by_model["BNet"][u]:
                why.append(f"{label} {u[:2]} unc. {by_model[label][u]:.4f} >= BNet's "
                           f"{by_model['BNet'][u]:.4f}")
    return not why, "; ".join(why)


def choose(rows: list[dict[str, Any]]) -> str | None:
    """The setting the rule picks among the measured ones (``None``: none qualifies)."""
    settings: dict[str, dict[str, dict[str, Any]]] = {}
    for row in rows:
        settings.setdefault(row["setting"], {})[row["model"]] = row
    best, best_crash = None, -1.0
    print("\nrule: baselines crash >= "
          f"{MIN_BASELINE_CRASH:.0%}, barrier models 0% crash and goal >= {MIN_GOAL:.0%}, "
          "ABNets' u1 / u2 unc. < BNet's")
    for name, by_model in settings.items():
        if not all(label in by_model for label in BASELINES + BARRIER_MODELS):
            print(f"  {name}: not every model measured")
            continue
        ok, why = qualifies(by_model)
        least = min(by_model[label]["crash_rate"] for label in BASELINES)
        print(f"  {name}: {'qualifies' if ok else 'no'} (least baseline crash {least:.0%})"
              + ("" if ok else f": {why}"))
        if ok and least > best_crash:
            best, best_crash = name, least
    print(f"choice: {best}")
    return best


def _slug(label: str) -> str:
    return label.lower().replace(" ", "_")


def measure(run: Path, runs: int, only: list[str] | None) -> list[dict[str, Any]]:
    summary = json.loads((run / "results.json").read_text())
    task = robot_task(summary["task"])
    seed = int(summary["results"][TABLE_ROWS[0][0]]["seed"])
    nominal_test = select_test_trajectory(load_test_set(Path(summary["test_data"]), task.name))
    nominal_goal = float(nominal_test.goal[0])
    models = {label: load_policy(run / "models" / _slug(label)) for label, _, _ in TABLE_ROWS
              if (run / "models" / _slug(label)).is_dir()}
    print(f"{run}: seed {seed}, nominal destination dst = {nominal_goal:.3f}, {runs} runs, "
          f"models {', '.join(models)}")
    rows = []
    for name, change in CANDIDATES:
        if only and name not in only:
            continue
        env = task.make_env(**change.get("env", {}))
        goal = change.get("goal", nominal_goal)
        reference = select_test_trajectory(generate_dataset(
            env, goals=torch.tensor([[goal]], dtype=env.dtype), seed=seed))
        noise = InputNoise(change.get("noise", 0.1), shared=False)  # the note's protocol
        hocbf = task.hocbf(env) if "env" in change else None
        print(f"\n{name}: noise {noise.level:.0%} uniform per member, dst = {goal:.3f}, "
              f"expert min b {float(env.barrier(reference.states).min()):.2f}")
        print(f"  {'model':<12} {'crash':>6} {'goal':>6} {'u1 unc.':>8} {'u2 unc.':>8} "
              f"{'MSE':>8} {'SAFETY':>8} {'s':>5}")
        for label, trained in models.items():
            t0 = time.perf_counter()
            result = evaluate(trained.policy, env, reference, trained.stats, runs=runs,
                              noise=noise, seed=seed, goal_tol=task.goal_tol,
                              overtime=task.overtime, hocbf=hocbf)
            m = result.metrics
            seconds = time.perf_counter() - t0
            print(f"  {label:<12} {m.crash_rate:>6.0%} {m.goal_rate:>6.0%} "
                  f"{m.uncertainty[0]:>8.4f} {m.uncertainty[1]:>8.4f} {m.mse:>8.4f} "
                  f"{m.safety:>8.3f} {seconds:>5.1f}", flush=True)
            rows.append({"setting": name, "model": label, "seed": seed, "runs": runs,
                         "noise": noise.level, "dst": goal, **m.to_dict()})
    return rows


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished `abnet reproduce robot2d` folder")
    parser.add_argument("--runs", type=int, default=100, help="closed-loop runs per test")
    parser.add_argument("--only", action="append", help="test only this setting (repeatable)")
    parser.add_argument("--json", type=Path, help="also write the measurements here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = measure(args.run, args.runs, args.only)
    choose(rows)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
