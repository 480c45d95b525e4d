"""``abnet reproduce``: train and test the nine models of Tables 1 and 2, print the table.

A plan's stress test (``ReproducePlan.stress``) tests every model again in a harder setting
and prints a second table named after it. The output folder holds the generated data, one
folder per model (checkpoint, metrics and the closed-loop rollout, those of the stress test),
``results.json``, ``table.md`` and ``figures/``. Rerunning with the
same folder skips every finished model (and resumes an interrupted training).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .._errors import CheckpointError
from ..checkpoint import (
    CHECKPOINT_NAME,
    atomic_write,
    atomic_write_text,
    format_problem,
    load_checkpoint,
    run_lock,
)
from ..data import TrajectoryDataset, select_test_trajectory
from ..data._noise import InputNoise, noise_process
from ..eval._closed_loop import ClosedLoopResult, evaluate
from ..models import MODELS
from ..tasks import BENCHMARKS, TABLE_ROWS, robot_task
from ..train import (
    TrainedPolicy,
    load_dataset,
    load_policy,
    load_test_set,
    train,
)
from ..train._api import DATA_NAME
from ._jobs import Request, check_entry, check_rollout, read_cached_json, read_npz, run_jobs, say

__all__ = ["format_table", "reproduce_robots"]

TEST_NAME = "test.npz"


def _train_job(job: dict[str, Any]) -> dict[str, Any]:
    """Train one table model into its folder (a worker's job, or this process's)."""
    result = train(job["task"], job["model"], **job["kwargs"]).result
    seconds = 0.0 if result is None else sum(h["seconds"] for h in result.history)
    return {"label": job["label"], "train_seconds": seconds}


def _entry_checked(path: Path, entry: dict[str, Any] | None, env: Any, runs: int, label: str,
                   heads: int) -> dict[str, Any] | None:
    """A cached eval.json / stress.json entry when its metrics have the table's schema."""
    return check_entry(
        path, entry,
        numbers=("mse", "mse_std", "safety", "conservativeness_mean", "conservativeness_std",
                 "crash_rate", "diverged_rate", "runs", "heads", "seconds", "eval_seconds",
                 *(f"u{i}_uncertainty" for i in range(1, env.control_dim + 1))),
        maybe_numbers=("goal_rate", "val_loss", "train_seconds"),
        strings=("label", "model"),
        equal={"label": label, "runs": runs, "heads": heads})


def _rollout_checked(path: Path, env: Any, runs: int) -> dict[str, np.ndarray] | None:
    """A cached rollout's arrays when readable and shaped like ``runs`` runs in ``env``."""
    n, q, j = env.state_dim, env.control_dim, env.num_constraints
    return check_rollout(path, read_npz(path), {
        "states": ("R+1", runs, n), "controls": ("R", runs, q), "barrier": ("R+1", runs, j),
        "substep_barrier": ("R", runs, j), "labels": ("T", q), "reference_states": ("T", n)})


def _curve_checked(path: Path, points: list[Any] | None, env: Any) -> list[Any] | None:
    """scalable.json's points when each is a metrics object of the table's schema."""
    if points is None:
        say(f"the cached file {path} is dropped: its 'points' is not a list; computing it "
            "again")
        return None
    for i, point in enumerate(points):
        if not isinstance(point, dict) or check_entry(
                path, point, numbers=("heads", "mse", *(
                    f"u{k}_uncertainty" for k in range(1, env.control_dim + 1)))) is None:
            if not isinstance(point, dict):
                say(f"the cached file {path} is dropped: its point {i} is {point!r}, not an "
                    "object; computing it again")
            return None
    return points


def _slug(label: str) -> str:
    return label.lower().replace(" ", "_")


def _save_rollout(path: Path, result: ClosedLoopResult) -> None:
    arrays = {
        "states": result.states.numpy(), "controls": result.controls.numpy(),
        "barrier": result.barrier.numpy(), "substep_barrier": result.substep_barrier.numpy(),
        "labels": result.labels.numpy(), "reference_states": result.reference_states.numpy(),
    }
    atomic_write(path, lambda handle: np.savez_compressed(handle, **arrays))


def _cached_dataset(path: Path, task: str) -> TrajectoryDataset | None:
    """A dataset cached in the output folder, or ``None`` when missing or unreadable (said)."""
    if not path.is_file():
        return None
    try:
        return load_dataset(path, task)
    except ValueError as err:
        say(f"{err}; generating it again")
        return None


def _checkpoint_status(folder: Path) -> str | None:
    """``"finished"``, ``"partial"``, or ``None`` for no readable checkpoint (said on stderr)."""
    ckpt = folder / CHECKPOINT_NAME
    if not ckpt.is_file():
        return None
    try:
        state = load_checkpoint(ckpt)
    except CheckpointError as err:
        say(f"{err}; training it again")
        return None
    problem = format_problem(state)
    if problem is not None:
        say(f"{ckpt} was {problem}; training it again")
        return None
    return "finished" if state.get("finalized") else "partial"


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _data_key(path: Path) -> dict[str, str]:
    """The cache key of training data: the content of the file (and of its validation file).

    By content, not by path, so a relative ``--out``, another working directory or a moved
    folder finds its models again.
    """
    key = {"sha256": _file_digest(path)}
    if "train" in path.name:
        sibling = path.with_name(path.name.replace("train", "valid"))
        if sibling.is_file():  # train() validates on it
            key["valid_sha256"] = _file_digest(sibling)
    return key


def _same_plan(saved: Any, want: dict[str, Any], legacy_data: str) -> bool:
    """``saved == want``, also for entries that recorded the data path as typed."""
    if not isinstance(saved, dict):
        return False
    if saved.get("data") == legacy_data:
        saved = {**saved, "data": want["data"]}
    return saved == want


def _slice_heads(trained: TrainedPolicy, k: int) -> Any:
    """The first ``k`` heads of a tied ABNet-sc, fused by eq. (10) from validation losses."""
    from ..models import build_policy

    full = trained.policy
    cfg = full.config()
    small = build_policy(cfg["name"], full.hocbf, full.in_features, hidden=full.hidden,
                         heads=k, options=cfg["options"], finalized=True)
    state = {}
    for key, value in full.state_dict().items():
        state[key] = value[:k] if key.startswith("net.trunk.") or key == "net.theta" else value
    small.load_state_dict(state)
    losses = trained.metadata.get("finalize", {}).get("head_losses")
    if losses and k > 1:
        small.net.set_weights_from_losses(torch.tensor(losses[:k]).clamp_min(1e-12))
    small.eval()
    return small.to(next(full.parameters()).device)


def reproduce_robots(request: Request) -> dict[str, Any]:
    """Tables 1 and 2 (``abnet.reproduce.reproduce("robot2d" | "manipulator")``).

    Training jobs run in ``request.workers`` processes, the longest first (each with this
    process's torch thread count; 1: all in this process), after the plan's ``solo`` jobs,
    which run alone in this process on the threads of all the workers; the tests in this
    process.
    """
    task, plan, notes, quick, out, data, seed, models = (
        request.task, request.plan, request.notes, request.quick, request.out, request.data,
        request.seed, request.models)
    workers = request.workers
    started = time.perf_counter()
    spec = robot_task(task)
    with run_lock(out):  # a writable folder; removes the temporary files of killed writes
        pass
    rows = [r for r in TABLE_ROWS if models is None or r[0] in models]
    if models is not None:
        unknown = sorted(set(models) - {r[0] for r in TABLE_ROWS})
        if unknown:
            raise ValueError(f"unknown model label(s) {unknown}; choose from "
                             f"{', '.join(r[0] for r in TABLE_ROWS)}")
    say(f"abnet reproduce {task}{' --quick' if quick else ''} -> {out}")
    if notes:
        say("reduced from the paper's setting: " + "; ".join(notes))

    # ---------------------------------------------------------------- data
    env = spec.make_env()
    if data is not None:
        train_data: Any = Path(data)
        data_desc = str(data)
        if not train_data.is_file():
            raise FileNotFoundError(f"no data file {data}")
        data_key = _data_key(train_data)
    else:
        from ..experts import generation_settings

        cached = out / DATA_NAME
        train_data = _cached_dataset(cached, task)
        wanted = {"n_trajectories": plan.trajectories, "seed": seed, "explore": plan.explore}
        if train_data is not None and generation_settings(train_data) != wanted:
            say(f"{cached} was generated with other settings; generating it again")
            train_data = None
        if train_data is None:
            say(f"generating {plan.trajectories} expert trajectories ...")
            t0 = time.perf_counter()
            from ..experts import generate_dataset

            train_data = generate_dataset(env, n_trajectories=plan.trajectories, seed=seed,
                                          explore=plan.explore)
            train_data.save(cached)
            say(f"  {len(train_data)} samples in {time.perf_counter() - t0:.1f} s -> {cached}")
        data_desc = str(cached)
        data_key = _data_key(cached)
        train_data = cached  # (saved above: what the training jobs load)
    test_path = out / TEST_NAME
    if data is not None and Path(data).suffix == ".mat":
        # Test on the file's own trajectories at full rate (the authors' valid file holds
        # every tenth row of the same trajectories), not on this package's expert.
        test_set = load_test_set(Path(data), task)
        test_path = Path(data)
    elif (cached_test := _cached_dataset(test_path, task)) is not None:
        test_set = cached_test
    else:
        from ..experts import generate_dataset

        test_set = generate_dataset(env, n_trajectories=plan.test_trajectories,
                                    seed=seed + 1000)
        test_set.save(test_path)
    test = select_test_trajectory(test_set)
    say(f"test trajectory {test.trajectory_id} of {test_path} (goal {test.goal.tolist()}, "
        f"{len(test.labels)} steps)")
    shared = plan.noise_draws == "shared"  # (the plan checked it)
    noise = InputNoise(plan.noise, shared=shared)

    # ------------------------------------------------------------- models
    def trained_of(label: str) -> dict[str, Any]:
        # the cache key of a model's training (plan.json)
        return {"epochs": plan.epochs, "runs": plan.runs, "heads": plan.heads[label],
                "seed": seed, "data": data_key, "overtime": spec.overtime,
                "batch_size": plan.batch_size,
                # (only when set: the entries cached before the option still match)
                **({"fused_adam": True} if plan.fused_adam else {})}

    def want_of(label: str) -> dict[str, Any]:
        # the cache key of its tests (eval.json, the scalable curve, stress.json): the
        # training's and the noise process (a per-member result never serves a shared run)
        return {**trained_of(label), "noise_draws": plan.noise_draws}

    def evaluated(label: str) -> dict[str, Any] | None:
        # the cached table entry of a model, when it is this plan's and its rollout reads
        folder = out / "models" / _slug(label)
        if folder.is_dir():
            with run_lock(folder):  # removes the temporary files of killed writes
                pass
        rollout_path = folder / "rollout.npz"
        saved = read_cached_json(folder / "eval.json") if rollout_path.is_file() else None
        if (saved is not None and _same_plan(saved.get("plan"), want_of(label), data_desc)
                and _entry_checked(folder / "eval.json", saved, env, plan.runs, label,
                                   plan.heads[label]) is not None
                and _rollout_checked(rollout_path, env, plan.runs) is not None):
            return saved
        return None

    # Training first: every model still to train is a job (in a pool of worker processes for
    # workers > 1; they write only their own model folders), then the tests in this process.
    # (Training writes no eval.json, so the cached entries hold for the tests below.)
    cached_entries = {label: evaluated(label) for label, _, _ in rows}
    jobs = []
    for label, name, _ in sorted(rows, key=lambda r: BENCHMARKS[task].train_order.index(r[0])):
        folder = out / "models" / _slug(label)
        if cached_entries[label] is not None:
            continue
        plan_file = folder / "plan.json"
        same_plan = _same_plan(read_cached_json(plan_file), trained_of(label), data_desc)
        status = _checkpoint_status(folder)
        if same_plan and status == "finished":
            continue
        resume = same_plan and status == "partial"
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(plan_file, json.dumps(trained_of(label)) + "\n")
        solo = workers > 1 and label in plan.solo
        jobs.append({"label": label, "task": task, "model": name, "solo": solo,
                     "threads": torch.get_num_threads() * (workers if solo else 1),
                     "kwargs": {
                         "heads": plan.heads[label], "data": train_data, "epochs": plan.epochs,
                         "batch_size": plan.batch_size, "seed": seed, "out": folder,
                         "resume": resume, "overwrite": not resume,
                         "fused_adam": plan.fused_adam, "tensorboard": request.tensorboard,
                         "device": request.device}})
    if jobs:
        alone = [job for job in jobs if job["solo"]]
        pooled = workers > 1 and len(jobs) - len(alone) > 1
        say(f"training {len(jobs)} model(s)"
            + (f", first {', '.join(job['label'] for job in alone)} alone on "
               f"{alone[0]['threads']} threads" if alone else "")
            + (f", in {min(workers, len(jobs) - len(alone))} worker processes" if pooled
               else ""))
        for job in jobs:  # (bars of parallel workers would garble each other)
            job["kwargs"]["progress"] = job["solo"] or not pooled
        for done in run_jobs(_train_job, jobs, workers):
            say(f"  {done['label']}: trained in {done['train_seconds']:.0f} s")

    results: dict[str, dict[str, Any]] = {}
    rollouts: dict[str, Path] = {}
    for i, (label, name, _) in enumerate(rows, start=1):
        heads = plan.heads[label]
        folder = out / "models" / _slug(label)
        metrics_path, rollout_path = folder / "eval.json", folder / "rollout.npz"
        want = want_of(label)
        saved = cached_entries[label]
        if saved is not None:
            say(f"[{i}/{len(rows)}] {label}: done earlier, skipped")
            results[label], rollouts[label] = saved, rollout_path
            continue
        say(f"[{i}/{len(rows)}] {label}: testing ({name}, {heads} head(s), {plan.runs} runs)")
        trained = load_policy(folder, device=request.device)
        train_seconds = sum(h["seconds"] for h in trained.metadata["history"])
        t1 = time.perf_counter()
        result = evaluate(trained.policy, env, test, trained.stats, runs=plan.runs,
                          noise=noise, seed=seed, goal_tol=spec.goal_tol,
                          overtime=spec.overtime)
        entry = {
            "label": label, "model": name, "heads": heads,
            **result.to_dict(),
            "train_seconds": train_seconds, "eval_seconds": time.perf_counter() - t1,
            "val_loss": trained.metadata["history"][-1]["val_loss"]
            if trained.metadata["history"] else None,
            "certified_model": MODELS[name].certified,
            "plan": want,
        }
        _save_rollout(rollout_path, result)
        atomic_write_text(metrics_path, json.dumps(entry, indent=2) + "\n")
        results[label], rollouts[label] = entry, rollout_path
        m = result.metrics
        say(f"  MSE {m.mse:.4g}, SAFETY {m.safety:.3f}, CONSER. {m.conservativeness_mean:.3f}, "
            f"crash {m.crash_rate:.0%} (train {train_seconds:.0f} s, "
            f"eval {entry['eval_seconds']:.0f} s)")

    # -------------------------------------------------- scalable training curve
    scalable: list[dict[str, Any]] = []
    sc_folder = out / "models" / _slug("ABNet-10-sc")
    if "ABNet-10-sc" in results and _checkpoint_status(sc_folder) == "finished":
        curve_path = out / "scalable.json"
        want_curve = {"heads": list(plan.scalable_heads), "plan": results["ABNet-10-sc"]["plan"]}
        cached_curve = read_cached_json(curve_path)
        if (cached_curve is not None and cached_curve.get("key") == want_curve
                and _curve_checked(curve_path, cached_curve["points"] if isinstance(
                    cached_curve.get("points"), list) else None, env) is not None):
            scalable = cached_curve["points"]
            say("scalable-training curve: done earlier, skipped")
        else:
            say(f"scalable-training curve: ABNet-sc with {list(plan.scalable_heads)} heads")
            trained = load_policy(sc_folder, device=request.device)
            for k in plan.scalable_heads:
                if k > trained.policy.heads:
                    continue
                res = evaluate(_slice_heads(trained, k), env, test, trained.stats,
                               runs=plan.runs, noise=noise, seed=seed, goal_tol=spec.goal_tol,
                               overtime=spec.overtime)
                point = {"heads": k, **res.metrics.to_dict()}
                scalable.append(point)
                say(f"  {k} heads: MSE {point['mse']:.4g}, u1 unc. "
                    f"{point['u1_uncertainty']:.4f}, u2 unc. {point['u2_uncertainty']:.4f}")
            atomic_write_text(curve_path,
                              json.dumps({"key": want_curve, "points": scalable}, indent=2))

    # ---------------------------------------------------------------- stress test
    stress = None
    if plan.stress is not None and results:
        fresh = {label for label, _, _ in rows if cached_entries[label] is None}
        stress = _stress_test(spec, env, plan, out, rows, test, seed, want_of, fresh)

    # ------------------------------------------------------------ outputs
    table = format_table(task, results)
    print(table)
    text = table
    if stress is not None:
        stress_table = format_stress_table(task, stress)
        print()
        print(stress_table)
        text += "\n\n" + stress_table
    atomic_write_text(out / "table.md", text + "\n")
    figures = _figures(task, env, out, results, rollouts, scalable, test_set)
    if stress is not None:
        figures.append(_stress_figure(task, env, out, rollouts, stress))
    summary = {
        "task": task, "quick": quick, "plan": asdict(plan), "reductions": notes,
        "data": data_desc, "test_data": str(test_path), "noise_process": noise_process(shared),
        "test_trajectory": int(test.trajectory_id), "results": results,
        "paper": BENCHMARKS[task].paper, "scalable": scalable,
        "stress": None if stress is None else {k: v for k, v in stress.items()
                                               if k != "rollouts"},
        "figures": figures, "seconds": time.perf_counter() - started,
    }
    atomic_write_text(out / "results.json", json.dumps(summary, indent=2) + "\n")
    say(f"wrote {out / 'results.json'}, {out / 'table.md'} and {len(figures)} figures "
        f"({summary['seconds']:.0f} s)")
    return summary


STRESS_ENTRY = "stress.json"
STRESS_ROLLOUT = "stress_rollout.npz"


def _stress_test(
    spec: Any, env: Any, plan: Any, out: Path, rows: list[tuple[str, str, int]],
    test: Any, seed: int, want_of: Any, fresh: set[str],
) -> dict[str, Any]:
    """Test every model of ``rows`` again in ``plan.stress``'s setting (cached per model).

    The models of ``fresh`` (tested again at the nominal test in this run) are tested again
    here too, whatever their cached entry says.

    Returns:
        ``{"name", "setting" (the StressTest as JSON), "reference" (goal, start, steps,
        expert min b), "results" {label: entry}, "rollouts" {label: path}}``.
    """
    from ..experts import generate_dataset

    stress = plan.stress
    setting = json.loads(json.dumps(asdict(stress)))
    try:
        stress_env = spec.make_env(**stress.env)
    except TypeError as err:
        raise ValueError(f"plan.stress.env {stress.env!r} does not build the {spec.name} "
                         f"environment: {err}") from None
    if stress_env.num_constraints != env.num_constraints:
        raise ValueError(f"plan.stress.env must keep the environment's {env.num_constraints} "
                         f"constraint(s) (the models' QP layout), got "
                         f"{stress_env.num_constraints}")
    dtype = stress_env.dtype
    goal = test.goal if stress.goal is None else torch.tensor(stress.goal)
    start = test.x0 if stress.start is None else torch.tensor(stress.start)
    goal, start = goal.to(dtype).reshape(1, -1), start.to(dtype).reshape(1, -1)
    expert = None if spec.expert is None else spec.expert(stress_env)
    reference = select_test_trajectory(generate_dataset(
        stress_env, expert, goals=goal, x0=start, steps=int(test.labels.shape[0]), seed=seed))
    reference_info = {"goal": goal[0].tolist(), "start": start[0].tolist(),
                      "steps": int(reference.labels.shape[0]),
                      "expert_min_barrier": float(stress_env.barrier(reference.states).min())}
    noise = InputNoise(plan.noise if stress.noise is None else stress.noise,
                       shared=plan.noise_draws == "shared")
    hocbf = spec.hocbf(stress_env) if stress.env else None
    say(f"stress test: {stress.name} ({noise.level:.0%} input noise, "
        f"{noise_process(noise.shared)}, {plan.runs} runs)")
    results: dict[str, dict[str, Any]] = {}
    rollouts: dict[str, Path] = {}
    for label, name, _ in rows:
        folder = out / "models" / _slug(label)
        entry_path, rollout_path = folder / STRESS_ENTRY, folder / STRESS_ROLLOUT
        want = {"plan": want_of(label), "stress": setting}
        fresh_model = label in fresh
        saved = (read_cached_json(entry_path)
                 if rollout_path.is_file() and not fresh_model else None)
        if (saved is not None and saved.get("key") == want
                and _entry_checked(entry_path, saved, stress_env, plan.runs, label,
                                   plan.heads[label]) is not None
                and _rollout_checked(rollout_path, stress_env, plan.runs) is not None):
            say(f"  {label}: done earlier, skipped")
            results[label], rollouts[label] = saved, rollout_path
            continue
        trained = load_policy(folder)
        t1 = time.perf_counter()
        result = evaluate(trained.policy, stress_env, reference, trained.stats,
                          runs=plan.runs, noise=noise, seed=seed, goal_tol=spec.goal_tol,
                          overtime=spec.overtime, hocbf=hocbf)
        entry = {"label": label, "model": name, "heads": plan.heads[label],
                 **result.to_dict(), "eval_seconds": time.perf_counter() - t1,
                 "certified_model": MODELS[name].certified, "key": want}
        _save_rollout(rollout_path, result)
        atomic_write_text(entry_path, json.dumps(entry, indent=2) + "\n")
        results[label], rollouts[label] = entry, rollout_path
        m = result.metrics
        say(f"  {label}: crash {m.crash_rate:.0%}, goal {m.goal_rate:.0%}, u1 unc. "
            f"{m.uncertainty[0]:.4f}, u2 unc. {m.uncertainty[1]:.4f}")
    return {"name": stress.name, "setting": setting, "reference": reference_info,
            "env": stress_env.settings(), "results": results, "rollouts": rollouts}


def format_stress_table(task: str, stress: dict[str, Any]) -> str:
    """The stress test's table: the models' columns of :func:`format_table`, no paper values.

    Args:
        task: ``"robot2d"`` or ``"manipulator"``.
        stress: ``{"name", "setting", "results" {label: entry}}`` as in ``results.json``.
    """
    results = stress["results"]
    lines = [f"Stress test ({task}): {stress['name']}{_protocol(results)}. The barrier models' "
             "QPs read b(x) of this setting; the other models only what they learned from "
             "data. MSE against the expert's run in it.", "",
             "| Model | MSE | Safety (>=0) | Conser. | u1 unc. | u2 unc. | crash | goal | "
             "guar. | eval s |", "|" + "---|" * 10]
    for label, _, _ in TABLE_ROWS:
        if label not in results:
            continue
        r = results[label]
        lines.append(
            f"| {label} | {_fmt(r['mse'], 4)} ± {_fmt(r['mse_std'], 4)} | {_fmt(r['safety'])} "
            f"| {_fmt(r['conservativeness_mean'])} ± {_fmt(r['conservativeness_std'])} "
            f"| {_fmt(r['u1_uncertainty'], 4)} | {_fmt(r['u2_uncertainty'], 4)} "
            f"| {r['crash_rate']:.0%} | {r['goal_rate']:.0%} "
            f"| {'yes' if r['certified_model'] else 'no'} | {r['eval_seconds']:.0f} |"
        )
    return "\n".join(lines)


def _points(task: str, env: Any, states: np.ndarray) -> np.ndarray:
    """The plotted point of each state: the robot's position or the end effector's."""
    if task == "manipulator":
        return env.end_effector(torch.from_numpy(states)).numpy()
    return states[..., :2]


def _stress_figure(task: str, env: Any, out: Path, rollouts: dict[str, Path],
                   stress: dict[str, Any]) -> str:
    """``figures/stress.png``: nominal and stress runs of a baseline and a barrier model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..envs import BatchedEnv

    spec = robot_task(task)
    stress_env: BatchedEnv = spec.make_env(**stress["setting"]["env"])
    labels = stress["rollouts"]
    baseline = next((m for m in ("E2E", "E2Es-MCD", "E2Es-DR") if m in labels), None)
    barrier = next((m for m in ("ABNet-100", "ABNet-10", "BNet") if m in labels), None)
    shown = [m for m in (baseline, barrier) if m is not None] or list(labels)[:1]
    colors = {baseline: "tab:purple", barrier: "tab:blue"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharex=True, sharey=True)
    panels = (("nominal test", env, rollouts), (f"stress: {stress['name']}", stress_env, labels))
    box: list[np.ndarray] = []  # (what the view holds: the expert runs and the obstacles)
    for ax, (title, panel_env, paths) in zip(axes, panels, strict=True):
        ref = None
        for cx, cy, r in getattr(panel_env, "obstacles", ()):
            ax.add_patch(plt.Circle((cx, cy), r, color="grey", alpha=0.4))
            box.append(np.array([[cx - r, cy - r], [cx + r, cy + r]]))
        for label in shown:
            if label not in paths:
                continue
            d = np.load(paths[label])
            p = _points(task, panel_env, d["states"])
            crashed = (np.minimum(d["barrier"].min(axis=(0, 2)),
                                  d["substep_barrier"].min(axis=(0, 2))) < 0).mean()
            color = colors.get(label, "tab:green")
            for k in range(p.shape[1]):
                ax.plot(p[:, k, 0], p[:, k, 1], color=color, alpha=0.15, lw=0.8)
            ax.plot([], [], color=color, label=f"{label} ({crashed:.0%} of runs crashed)")
            ref = _points(task, panel_env, d["reference_states"])
        if ref is not None:
            ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="expert")
            box.append(ref[:, :2])
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.legend(fontsize=8, loc="lower right")
    if box:  # (runs past the goal in the overtime are cut off)
        lo, hi = np.concatenate(box).min(0), np.concatenate(box).max(0)
        pad = 0.1 * (hi - lo).max()
        axes[0].set_xlim(lo[0] - pad, hi[0] + pad)
        axes[0].set_ylim(lo[1] - 3 * pad, hi[1] + pad)
    fig.tight_layout()
    path = out / "figures" / "stress.png"
    atomic_write(path, lambda handle: fig.savefig(handle, format="png", dpi=120))
    plt.close(fig)
    return str(path)


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None:
        return "-"
    if value != 0 and (abs(value) < 10 ** -(digits - 1) or abs(value) >= 1e4):
        return f"{value:.1e}"
    return f"{value:.{digits}f}"


def _protocol(results: dict[str, dict[str, Any]]) -> str:
    """``"; input noise 10% uniform, <noise process>, N runs"`` of a table's entries."""
    first = next(iter(results.values()), {})
    noise = first.get("noise")
    if noise is None:
        return ""
    shared = first.get("shared_noise")
    process = (noise_process(shared) if isinstance(shared, bool)
               else first.get("noise_members", "noise process not recorded"))
    return (f"; input noise {noise:.0%} {first.get('noise_mode', 'uniform')}, {process}, "
            f"{first.get('runs')} runs")


def format_table(task: str, results: dict[str, dict[str, Any]]) -> str:
    """Markdown table in the paper's layout: ours, with the paper's value in brackets.

    The title states the test's protocol (noise level and mode, noise process, runs) when the
    entries record it.
    """
    paper = BENCHMARKS[task].paper
    head = ("| Model | MSE | Safety (>=0) | Conser. | u1 unc. | u2 unc. | crash | goal | "
            "guar. | train s | eval s |")
    lines = [f"{'Table 1' if task == 'robot2d' else 'Table 2'} ({task}): ours [paper]"
             f"{_protocol(results)}", "",
             head, "|" + "---|" * 11]
    for label, _, _ in TABLE_ROWS:
        if label not in results:
            continue
        r, p = results[label], paper[label]
        lines.append(
            f"| {label} "
            f"| {_fmt(r['mse'], 4)} ± {_fmt(r['mse_std'], 4)} [{_fmt(p['mse'], 4)} ± "
            f"{_fmt(p['mse_std'], 4)}] "
            f"| {_fmt(r['safety'])} [{_fmt(p['safety'])}] "
            f"| {_fmt(r['conservativeness_mean'])} ± {_fmt(r['conservativeness_std'])} "
            f"[{_fmt(p['conservativeness_mean'])} ± {_fmt(p['conservativeness_std'])}] "
            f"| {_fmt(r['u1_uncertainty'], 4)} [{_fmt(p['u1_uncertainty'], 4)}] "
            f"| {_fmt(r['u2_uncertainty'], 4)} [{_fmt(p['u2_uncertainty'], 4)}] "
            f"| {r['crash_rate']:.0%} | {r['goal_rate']:.0%} "
            f"| {'yes' if r['certified_model'] else 'no'} "
            f"| {r['train_seconds']:.0f} | {r['eval_seconds']:.0f} |"
        )
    return "\n".join(lines)


def _figures(
    task: str,
    env: Any,
    out: Path,
    results: dict[str, dict[str, Any]],
    rollouts: dict[str, Path],
    scalable: list[dict[str, Any]],
    test_set: TrajectoryDataset,
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    written: list[str] = []
    data = {label: dict(np.load(path)) for label, path in rollouts.items()}
    dt = env.dt
    pair = [m for m in ("BNet", "ABNet-100") if m in data]
    colors = {"BNet": "tab:red", "ABNet-100": "tab:blue"}

    def save(fig: Any, name: str) -> None:
        path = folder / name
        fig.tight_layout()
        atomic_write(path, lambda handle: fig.savefig(handle, format="png", dpi=120))
        plt.close(fig)
        written.append(str(path))

    if pair:  # control profiles with their spread over runs (Figs. 2, 5, 6)
        first = data[pair[0]]
        q = first["controls"].shape[-1]
        fig, axes = plt.subplots(1, q, figsize=(5 * q, 3.5))
        for i, ax in enumerate(np.atleast_1d(axes)):
            t = np.arange(first["labels"].shape[0]) * dt
            ax.plot(t, first["labels"][:, i], "k--", lw=1, label="expert label")
            for label in pair:
                u = data[label]["controls"][:, :, i]
                tu = np.arange(u.shape[0]) * dt
                ax.fill_between(tu, u.min(1), u.max(1), color=colors[label], alpha=0.25)
                ax.plot(tu, u.mean(1), color=colors[label], lw=1.2,
                        label=f"{label} (mean, min-max over runs)")
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"u{i + 1}")
            ax.legend(fontsize=7)
        save(fig, "controls.png")

    if data:  # closed-loop trajectories around the obstacle (Figs. 3, 4)
        fig, ax = plt.subplots(figsize=(6, 5))

        for cx, cy, r in env.obstacles:
            ax.add_patch(plt.Circle((cx, cy), r, color="grey", alpha=0.4))
        shown = [m for m in ("E2E", "BNet", "ABNet-100") if m in data] or list(data)[:1]
        style = {"E2E": "tab:purple", "BNet": "tab:red", "ABNet-100": "tab:blue"}
        for label in shown:
            p = _points(task, env, data[label]["states"])
            for k in range(p.shape[1]):
                ax.plot(p[:, k, 0], p[:, k, 1], color=style.get(label, "tab:green"),
                        alpha=0.15, lw=0.8, label=label if k == 0 else None)
        ref = _points(task, env, next(iter(data.values()))["reference_states"])
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="expert")
        ax.set_aspect("equal")
        ax.legend(fontsize=8)
        ax.set_title("closed-loop trajectories under input noise")
        save(fig, "trajectories.png")

        fig, ax = plt.subplots(figsize=(7, 4))  # b(x(t)) over time
        for label, d in data.items():
            b = d["barrier"].min(-1)  # (T + 1, N)
            t = np.arange(b.shape[0]) * dt
            line = ax.plot(t, b.mean(1), lw=1.2, label=label)[0]
            ax.fill_between(t, b.min(1), b.max(1), color=line.get_color(), alpha=0.15)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("b(x(t))")
        ax.set_title("safety function over time (mean, min-max over runs)")
        ax.legend(fontsize=7, ncol=3)
        save(fig, "barrier.png")

    if scalable:  # scalable training (Figs. 2 and 3, right)
        k = [p["heads"] for p in scalable]
        fig, ax = plt.subplots(figsize=(5.5, 3.5))
        ax.plot(k, [p["mse"] for p in scalable], "o-", color="tab:blue", label="MSE")
        ax.set_xlabel("number of heads (scalable training)")
        ax.set_ylabel("MSE", color="tab:blue")
        ax2 = ax.twinx()
        for i, style in ((1, "s--"), (2, "^--")):
            ax2.plot(k, [p[f"u{i}_uncertainty"] for p in scalable], style,
                     label=f"u{i} uncertainty")
        ax2.set_ylabel("uncertainty")
        ax2.legend(fontsize=8, loc="upper right")
        save(fig, "scalable.png")
    return written
