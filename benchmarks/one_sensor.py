"""ABNet against BNet with one sensor: robot2d on the authors' data, destinations held out.

Usage::

    .venv/bin/python benchmarks/one_sensor.py --out /tmp/one_sensor            # all variants
    .venv/bin/python benchmarks/one_sensor.py --out /tmp/one_sensor --variants clean,na-shared

Every variant trains a BNet and an ABNet-10 (20 epochs, each seed of ``--seeds``, the authors'
hyperparameters)
on the authors' ``dataM_train.mat`` / ``dataM_valid.mat`` with the trajectories of the held-out
destinations removed from both files, then runs the closed-loop test (100 runs, as ``abnet
eval``) from each held-out trajectory's start under three noise processes:

* ``uniform, shared``: 10% of the input magnitude, one draw per step for the whole model
  (one sensor);
* ``gaussian, shared``: std 0.1 on the normalised input, one draw per step;
* ``gaussian, per member``: the authors' protocol (every head and the lower branch its own).

Two sets of destinations are held out: ``--tune`` (where options are compared and defaults
picked) and ``--confirm`` (looked at only to confirm a choice). Neither is in any training
file. The table gives, per process and set, the mean over destinations and seeds of MSE,
crash rate, goal rate and UNCERTAINTY u1 / u2, and the ABNet-10 / BNet ratios of those means
of u1 and u2 within a variant (and, with several seeds, the range of the per-seed ratios). The
closed-loop tests of seed ``s`` draw their noise from seed ``s``.

Variants (``--variants``, comma separated), a training and optionally ``+`` a filter:

* ``clean``: today's training;
* ``na-shared`` / ``na-member``: noise-aware training (``train(..., train_noise=...)``) with
  the test's uniform 10% noise, one shared draw / one draw per member; ``na-gauss-shared``
  with the Gaussian 0.1 noise, one shared draw;
* ``const-lower``: the lower-order penalties learned constants (``constant_lower``);
* ``subsets`` / ``na-shared-subsets``: each head reads the observation without one feature
  (``input_subsets``; a no-op for BNet's one head), trained without / with shared noise;
* ``+lowpass`` / ``+predictive``: the training's models tested behind a first-order
  low-pass on the observation (``abnet.eval.InputFilter``, ``--alpha``; ``predictive``
  moves the previous estimate by the dynamics), the same filter for both models.

Trained models are kept in ``--out`` and reused when the same variant is asked again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from abnet.data import select_test_trajectory
from abnet.eval import InputNoise

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "robot2d"
PROCESSES = {
    "uniform, shared": InputNoise(0.1, "uniform", shared=True),
    "gaussian, shared": InputNoise(0.1, "gaussian", shared=True),
    "gaussian, per member": InputNoise(0.1, "gaussian", shared=False),
}
MODELS = (("BNet", "bnet", 1), ("ABNet-10", "abnet", 10))
TRAIN_NOISE = {
    "na-shared": InputNoise(0.1, "uniform", shared=True),
    "na-member": InputNoise(0.1, "uniform", shared=False),
    "na-gauss-shared": InputNoise(0.1, "gaussian", shared=True),
    "na-shared-subsets": InputNoise(0.1, "uniform", shared=True),
}
OPTIONS = {
    "const-lower": {"constant_lower": True},
    "subsets": {"input_subsets": True},
    "na-shared-subsets": {"input_subsets": True},
}
TRAININGS = ("clean", "na-shared", "na-member", "na-gauss-shared", "const-lower", "subsets",
             "na-shared-subsets")
FILTERS = ("lowpass", "predictive")


def _trajectory_goals(data) -> dict[int, float]:
    first = data.select(data.time_index == 0)
    return {int(i): float(g) for i, g in zip(first.trajectory_ids, first.goals[:, 0],
                                            strict=True)}


def _held_out_ids(data, dsts: list[float]) -> dict[float, int]:
    goals = _trajectory_goals(data)
    found = {}
    for dst in dsts:
        tid = min(goals, key=lambda i: abs(goals[i] - dst))
        if abs(goals[tid] - dst) > 0.05:
            sys.exit(f"no trajectory with destination {dst} (nearest {goals[tid]:.3f})")
        found[dst] = tid
    return found


def prepare(out: Path, data_dir: Path, dsts: list[float]) -> tuple[Path, Path, dict]:
    """The training files without the held-out trajectories, and the full-rate tests."""
    from abnet.train import load_dataset, load_test_set

    train = load_dataset(data_dir / "dataM_train.mat", "robot2d")
    valid = load_dataset(data_dir / "dataM_valid.mat", "robot2d")
    full = load_test_set(data_dir / "dataM_train.mat", "robot2d")
    out.mkdir(parents=True, exist_ok=True)
    kept = []
    for part, name in ((train, "train"), (valid, "valid")):
        ids = torch.tensor(list(_held_out_ids(part, dsts).values()))
        keep = ~torch.isin(part.trajectory_ids, ids)
        path = out / f"{name}_held_out.npz"
        part.select(keep).save(path)
        kept.append(path)
    tests = {dst: select_test_trajectory(full.trajectory(tid), dst)
             for dst, tid in _held_out_ids(full, dsts).items()}
    return kept[0], kept[1], tests


def train_variant(variant: str, out: Path, train_path: Path, valid_path: Path, epochs: int,
                  seed: int):
    """Train (or reload) the variant's BNet and ABNet-10."""
    from abnet.train import load_policy, train

    base = variant.split("+")[0]
    models = {}
    for label, name, heads in MODELS:
        folder = out / base / label if seed == 0 else out / f"seed{seed}" / base / label
        done = (folder / "train_summary.json").is_file()
        if done:
            models[label] = load_policy(folder)
            continue
        options = OPTIONS.get(base)
        trained = train("robot2d", name, heads=heads, data=train_path, valid=valid_path,
                        epochs=epochs, seed=seed, out=folder, progress=False,
                        options=options, train_noise=TRAIN_NOISE.get(base),
                        overwrite=folder.exists())
        (folder / "train_summary.json").write_text(json.dumps(
            {"seconds": trained.result.seconds, "epochs": epochs}) + "\n")
        models[label] = trained
    return models


def test_variant(variant: str, models: dict, tests: dict, runs: int, alpha: float,
                 seed: int) -> dict:
    """Closed-loop metrics per process, destination and model."""
    from abnet.eval import InputFilter, evaluate

    kind = variant.split("+")[1] if "+" in variant else None
    filt = None if kind is None else InputFilter(alpha, predict=kind == "predictive")
    rows = {}
    for process, noise in PROCESSES.items():
        for dst, test in tests.items():
            for label, trained in models.items():
                env = trained.task.make_env()
                res = evaluate(trained.policy, env, test, trained.stats, runs=runs,
                               noise=noise, seed=seed, goal_tol=trained.task.goal_tol,
                               overtime=trained.task.overtime, input_filter=filt)
                m = res.metrics.to_dict()
                rows[f"{process}|{dst}|{label}"] = {
                    k: m[k] for k in ("mse", "crash_rate", "goal_rate", "u1_uncertainty",
                                      "u2_uncertainty")}
    return rows


def table(results: dict, shown: list[str], seeds: list[int], tune: list[float],
          confirm: list[float]) -> str:
    lines = ["| process | set | variant | model | MSE | crash | goal | u1 | u2 | "
             "u1 / BNet | u2 / BNet |", "|" + "---|" * 11]

    def mean(cells: list[dict]) -> dict:
        return {k: sum(c[k] for c in cells) / len(cells) for k in cells[0]}

    for process in PROCESSES:
        for set_name, dsts in (("tune", tune), ("confirm", confirm)):
            if not dsts:
                continue
            for variant in shown:
                per_seed = {}
                for seed in seeds:
                    rows = results[f"{variant}|seed{seed}"]
                    per_seed[seed] = {label: mean([rows[f"{process}|{d}|{label}"] for d in dsts])
                                      for label, _, _ in MODELS}
                for label, _, _ in MODELS:
                    m = mean([per_seed[s][label] for s in seeds])
                    ref = mean([per_seed[s]["BNet"] for s in seeds])
                    ratios = []
                    for key in ("u1_uncertainty", "u2_uncertainty"):
                        r = m[key] / max(ref[key], 1e-12)
                        each = [per_seed[s][label][key] / max(per_seed[s]["BNet"][key], 1e-12)
                                for s in seeds]
                        ratios.append(f"{r:.2f}" if len(seeds) == 1 or label == "BNet" else
                                      f"{r:.2f} ({min(each):.2f}-{max(each):.2f})")
                    lines.append(
                        f"| {process} | {set_name} | {variant} | {label} | {m['mse']:.4f} | "
                        f"{m['crash_rate']:.0%} | {m['goal_rate']:.0%} | "
                        f"{m['u1_uncertainty']:.4f} | {m['u2_uncertainty']:.4f} | "
                        f"{ratios[0]} | {ratios[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=SHARED,
                   help="folder with dataM_train.mat and dataM_valid.mat")
    p.add_argument("--out", type=Path, required=True, help="models and results folder")
    p.add_argument("--variants", default="clean,na-shared,na-member")
    p.add_argument("--tune", default="-5.01,2.99", help="held-out destinations to tune on")
    p.add_argument("--confirm", default="-7.01,-1.01,0.99,6.99",
                   help="held-out destinations to confirm on")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--alpha", type=float, default=0.8, help="the filters' weight")
    p.add_argument("--seeds", default="0", help="training (and test noise) seeds, e.g. 0,1,2")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if not (args.data / "dataM_train.mat").is_file():
        sys.exit(f"{args.data}: no dataM_train.mat (the authors' 2D-robot data)")
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(v for v in variants if v.split("+")[0] not in TRAININGS
                     or ("+" in v and v.split("+", 1)[1] not in FILTERS))
    if unknown:
        sys.exit(f"unknown variant(s) {unknown}; trainings: {', '.join(TRAININGS)}, "
                 f"filters: +{', +'.join(FILTERS)}")
    tune = [float(d) for d in args.tune.split(",") if d]
    confirm = [float(d) for d in args.confirm.split(",") if d]
    train_path, valid_path, tests = prepare(args.out, args.data, tune + confirm)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    seeds = [int(s) for s in args.seeds.split(",") if s]
    shown: list[str] = []
    for variant in variants:
        key = variant if "+" not in variant else f"{variant}-{args.alpha:g}"
        for seed in seeds:
            models = train_variant(variant, args.out, train_path, valid_path, args.epochs, seed)
            results[f"{key}|seed{seed}"] = test_variant(variant, models, tests, args.runs,
                                                        args.alpha, seed)
            results_path.write_text(json.dumps(results, indent=1) + "\n")
            print(f"{key}, seed {seed}: done", flush=True)
        shown.append(key)
    print(table(results, shown, seeds, tune, confirm))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
