"""``abnet reproduce driving``: Tables 3 and 4 of the paper (vision-based driving).

Generates NMPC episodes, trains the eight trained models, merges ABNet and ABNet-att into
ABNet-sc (Theorem 3.2), tests all nine in closed loop at the default image noise (Table 3)
and at 50% noise (Table 4), every row under the plan's noise process (``noise_draws``), and
at Table 4's noise the spread over noise on fixed scenarios (``spread``), measures the
head-scaling curve, prints both tables beside the paper's numbers and writes
``results.json``, ``tables.md`` and ``figures/``. Finished models and evaluations are skipped
on a rerun with the same output folder.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..checkpoint import (
    CHECKPOINT_NAME,
    atomic_write,
    atomic_write_text,
    load_checkpoint,
    load_driving_model,
    save_driving_model,
)
from ..data import DrivingDataset, generate_driving_dataset
from ..data._noise import noise_process
from ..envs.driving import Camera, DrivingConfig
from ..eval._driving import DrivingEvalResult, closed_loop_driving
from ..eval._metrics import noise_spread
from ..models import (
    DRIVING_MODELS,
    REGIONS,
    attention_masks,
    merge_driving,
    select_heads,
)
from ..tasks import BENCHMARKS
from ..tasks._paper import DRIVING_KEYS
from ..train._driving import held_out_r2, train_driving
from ..train._loop import parameter_digest
from ._jobs import Request, check_entry, check_rollout, read_cached_json, read_npz, run_jobs, say

__all__ = [
    "attention_columns",
    "attention_figure",
    "control_profiles",
    "controls_figure",
    "reproduce_driving",
]

# the metrics a cached driving entry may hold: numbers, or null where not measured
_METRICS = ("pass_rate", "diverged_rate", "safety", "conservativeness_mean",
            "conservativeness_std", "u1_uncertainty", "u2_uncertainty", "off_road_rate",
            "min_edge_distance", "runs", "steps", "noise", "seconds", "certified_rate",
            "outside_c_rate", "relaxed_rate", "u1_noise_spread", "u2_noise_spread")


SPREAD_KEYS = ("u1_noise_spread", "u2_noise_spread")


def _process(shared: bool, tables: dict[str, dict[str, dict[str, Any]]]) -> str:
    """The tables' noise process in words; per member, the rows on one CNN trunk named."""
    if shared:
        return noise_process(True)
    one = [label for table in tables.values() for label, m in table.items()
           if m.get("noise") and m.get("noise_draws") == 1 and m.get("members", 1) > 1]
    one = list(dict.fromkeys(one))
    if not one:
        return noise_process(False)
    return f"{noise_process(False)}; {', '.join(one)}: one shared CNN trunk, so one draw"


def _eval_cached(folder: Path, model_fn: Any, key: dict[str, Any], tag: str,
                 record: bool) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    metrics_path, roll_path = folder / f"eval_{tag}.json", folder / f"rollout_{tag}.npz"
    if metrics_path.is_file() and roll_path.is_file():
        saved = read_cached_json(metrics_path)
        if saved is not None and saved.get("key") == key:
            saved = check_entry(metrics_path, saved, numbers=("crash_rate",),
                                maybe_numbers=_METRICS)
            runs = key.get("runs", "N")
            shapes = {"states": ("T+1", runs, 5), "controls": ("T", runs, 2),
                      "obstacle": (runs, 2), **({"frames": ("T", 3, "H", "W")} if record else {})}
            roll = (None if saved is None
                    else check_rollout(roll_path, read_npz(roll_path), shapes))
            if roll is not None:
                return saved, roll
    res: DrivingEvalResult = model_fn()
    saved = {**res.metrics, "key": key}
    roll = {"states": res.states.numpy(), "controls": res.controls.numpy(),
            "obstacle": res.obstacle.numpy()}
    if record and res.frames is not None:
        roll["frames"] = res.frames.numpy()
    atomic_write(roll_path, lambda handle: np.savez_compressed(handle, **roll))
    atomic_write_text(metrics_path, json.dumps(saved, indent=2) + "\n")
    return saved, roll


def _train_job(job: dict[str, Any]) -> dict[str, Any]:
    """Train one model (a worker's job); the checkpoint lands in its folder."""
    res = train_driving(job["kind"], **job["kwargs"])
    last = res.history[-1]["train_loss"] if res.history else float("nan")
    return {"kind": job["kind"], "train_seconds": res.seconds, "last_loss": last}


def _eval_job(job: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop table run (a worker's job), through the evaluation cache."""
    model = load_driving_model(job["checkpoint"])[0]
    if parameter_digest(model) != job["key"]["parameters"]:  # pragma: no cover
        raise RuntimeError(f"{job['checkpoint']} changed while the reproduction ran")
    if job["heads"] is not None:
        model = select_heads(model, job["heads"])

    def run() -> DrivingEvalResult:
        res = closed_loop_driving(model, runs=job["runs"], noise=job["noise"],
                                  seed=job["seed"], steps=job["steps"],
                                  shared_noise=job["shared"], repeats=job["repeats"],
                                  record_frames=job["record"], progress=job["progress"])
        if job["repeats"] > 1:  # the noise-spread test: copies of each scenario
            spread = noise_spread(res.controls, job["repeats"]).tolist()
            res.metrics.update(u1_noise_spread=spread[0], u2_noise_spread=spread[1],
                               repeats=job["repeats"])
        return res

    tag = f"{'spread_' if job['repeats'] > 1 else ''}noise{job['noise']:g}"
    metrics, roll = _eval_cached(job["cache"], run, job["key"], tag, record=job["record"])
    return {"id": job["id"], "metrics": metrics, "roll": roll if job["record"] else None}


def _fmt(v: float | None, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{100 * v:.0f}%" if pct else f"{v:.3f}"


def format_driving_table(title: str, ours: dict[str, dict[str, Any]],
                         paper: dict[str, dict[str, float]]) -> str:
    """Markdown table of our metrics with the paper's in brackets.

    Rows whose metrics hold ``u1_noise_spread`` / ``u2_noise_spread`` (Table 4's noise-spread
    test) add a "u1 / u2 noise spread" column (no paper value: the paper does not measure it).
    """
    spread = any("u1_noise_spread" in m for m in ours.values())
    lines = [f"### {title}", "",
             "| model | CRASH | PASS | SAFETY | CONSER. | u1 UNC. | u2 UNC. |"
             + (" u1 / u2 noise spread |" if spread else ""),
             "|---|---|---|---|---|---|---|" + ("---|" if spread else "")]
    for label, p in paper.items():
        m = ours.get(label)
        if m is None:
            continue
        lines.append(
            f"| {label} | {_fmt(m['crash_rate'], True)} ({_fmt(p['crash_rate'], True)}) "
            f"| {_fmt(m['pass_rate'], True)} ({_fmt(p['pass_rate'], True)}) "
            f"| {_fmt(m['safety'])} ({_fmt(p['safety'])}) "
            f"| {_fmt(m['conservativeness_mean'])} ± {_fmt(m['conservativeness_std'])} "
            f"({_fmt(p['conservativeness_mean'])} ± {_fmt(p['conservativeness_std'])}) "
            f"| {_fmt(m['u1_uncertainty'])} ({_fmt(p['u1_uncertainty'])}) "
            f"| {_fmt(m['u2_uncertainty'])} ({_fmt(p['u2_uncertainty'])}) |"
            + (f" {_fmt(m.get('u1_noise_spread'))} / {_fmt(m.get('u2_noise_spread'))} |"
               if spread else "")
        )
    lines += ["", "Ours first, the paper's value in parentheses. SAFETY / CONSER. are in the "
              "units of our b = (s - s0)^2 + (d - d0)^2 - R^2 (R = 2 m), not VISTA's."]
    if spread:
        lines.append("Noise spread: the u_i UNCERTAINTY within groups of runs of one scenario "
                     "that differ only in their noise draws (std over the copies, mean over "
                     "time and scenarios), apart from the spread over scenarios.")
    return "\n".join(lines)


def format_r2_table(r2: dict[str, dict[str, float]], episodes: int) -> str:
    """Markdown table of each model's held-out R² of its targets (v*, δ*)."""
    frames = max((v["frames"] for v in r2.values()), default=0)
    lines = [f"### Held-out R² of the targets ({frames} frames of {episodes} validation "
             "episodes)", "", "| model | v* R² | δ* R² |", "|---|---|---|"]
    lines += [f"| {label} | {v['v']:.2f} | {v['delta']:.2f} |" for label, v in r2.items()]
    lines += ["", "The expert's frames and states, each episode from a zero LSTM state; the "
              "members' targets fused (ABNets: by their fusion weights; the others: averaged)."]
    return "\n".join(lines)


def _curve_index(k: int, a_heads: int, total: int) -> list[int]:
    """Heads of a ``k``-head sub-ABNet of ABNet-sc: alternate ABNet and ABNet-att heads."""
    b_heads = total - a_heads
    order = []
    for i in range(max(a_heads, b_heads)):
        if i < a_heads:
            order.append(i)
        if i < b_heads:
            order.append(a_heads + i)
    return order[:k]


def reproduce_driving(request: Request) -> dict[str, Any]:
    """Tables 3 and 4 (``abnet.reproduce.reproduce("driving")``).

    ``request.models`` may name kinds or labels (``bnet``, ``ABNet-att``); ``abnet-sc`` needs
    ``abnet`` and ``abnet-att``. Data generation, training and test jobs run in
    ``request.workers`` processes.
    """
    plan, notes, quick, out, data, seed, models = (
        request.plan, request.notes, request.quick, request.out, request.data, request.seed,
        request.models)
    workers = request.workers
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    by_label = {v[0].lower(): k for k, v in DRIVING_MODELS.items()}
    order = BENCHMARKS["driving"].rows
    kinds = list(order) if models is None else [by_label.get(m.lower(), m.lower())
                                                 for m in models]
    unknown = sorted(set(kinds) - set(order))
    if unknown:
        raise ValueError(f"unknown model(s) {unknown}; choose from {', '.join(order)}")
    say(f"abnet reproduce driving{' --quick' if quick else ''} -> {out}")
    if notes:
        say("reduced from the full setting: " + "; ".join(notes))

    # ------------------------------------------------------------------ data
    root = Path(data) if data is not None else out / "data"
    t0 = time.perf_counter()
    if data is None:
        rep = generate_driving_dataset(root, episodes=plan.episodes, steps=plan.steps, seed=seed,
                                       workers=workers, explore=plan.explore, progress=True)
        say(f"data: {len(rep.generated)} episodes generated, {len(rep.skipped)} reused "
            f"({time.perf_counter() - t0:.0f} s) in {root}")
    data_seconds = time.perf_counter() - t0

    # ---------------------------------------------------------------- training
    # Every model trains (and every table run evaluates) in its own job: in this process for
    # workers=1, else in a pool of worker processes of one torch thread-setting each.
    threads = torch.get_num_threads()
    pooled = workers > 1
    jobs = [{"kind": kind, "threads": threads, "kwargs": {
        "out": out / "models" / kind, "heads": plan.members.get(kind, DRIVING_MODELS[kind][1]),
        "data": root, "epochs": plan.epochs, "batch_size": plan.batch_size,
        "seq_len": plan.seq_len, "seed": seed, "options": plan.options.get(kind),
        "progress": not pooled, "overwrite": True, "tensorboard": request.tensorboard}}
        for kind in sorted((k for k in kinds if k != "abnet-sc"),
                           key=BENCHMARKS["driving"].train_order.index)]
    timing: dict[str, dict[str, float]] = {}
    t_train = time.perf_counter()
    for done in run_jobs(_train_job, jobs, workers):
        timing[done["kind"]] = {"train_seconds": done["train_seconds"]}
        say(f"{DRIVING_MODELS[done['kind']][0]}: trained {done['train_seconds']:.0f} s, last "
            f"loss {done['last_loss']:.4f}")
    trained = {kind: load_driving_model(out / "models" / kind)[0] for kind in timing}
    if "abnet-sc" in kinds:
        if not ("abnet" in trained and "abnet-att" in trained):
            raise ValueError("abnet-sc is merged from abnet and abnet-att; include both")
        folder = out / "models" / "abnet-sc"
        t1 = time.perf_counter()
        merged = merge_driving(trained["abnet"], trained["abnet-att"]).eval()
        save_driving_model(merged, folder / CHECKPOINT_NAME, merged_from=["abnet", "abnet-att"])
        trained["abnet-sc"] = merged
        timing["abnet-sc"] = {"train_seconds": timing["abnet"]["train_seconds"]
                              + timing["abnet-att"]["train_seconds"],
                              "merge_seconds": time.perf_counter() - t1}
    train_wall = time.perf_counter() - t_train
    # does each model read its targets off the images? (held-out episodes of its training)
    # (every model of a dataset holds out the same episodes, see split_episodes)
    first = next(kind for kind in kinds if kind != "abnet-sc")
    val_episodes = load_checkpoint(out / "models" / first)["metadata"]["val_episodes"]
    dataset = DrivingDataset(root)
    target_r2 = {DRIVING_MODELS[kind][0]: held_out_r2(trained[kind], dataset, val_episodes)
                 for kind in kinds if trained[kind].config.formulation == "targets"}

    # -------------------------------------- evaluation and the head-scaling curve
    digests = {kind: parameter_digest(model) for kind, model in trained.items()}
    shared = plan.noise_draws == "shared"  # (the plan checked it)
    scenarios, repeats = plan.spread

    def eval_job(kind: str, noise: float, cache: Path, record: bool,
                 heads: list[int] | None = None, curve: list[int] | None = None,
                 repeat: int = 1) -> dict[str, Any]:
        # a table run (curve None) or a head-scaling point (curve: its heads, the cache key;
        # the model is the sub-ABNet of heads, or the whole model for heads None); repeat > 1:
        # the noise-spread test, plan.spread's scenarios each run `repeat` times
        runs = plan.runs if repeat == 1 else scenarios * repeat
        key: dict[str, Any] = {"runs": runs, "steps": plan.eval_steps, "noise": noise,
                               "seed": seed, "parameters": digests[kind]}
        if noise != 0:  # (without noise both processes are the same runs)
            key["noise_draws"] = plan.noise_draws
        if curve is not None:
            key["heads"] = curve
        if repeat > 1:
            key["repeats"] = repeat
        return {"checkpoint": out / "models" / kind, "heads": heads, "cache": cache,
                "key": key, "noise": noise, "record": record, "threads": threads,
                "runs": runs, "steps": plan.eval_steps, "seed": seed + 1,
                "shared": shared, "repeats": repeat, "progress": not pooled}

    evals: dict[tuple[str, str], dict[str, Any]] = {}
    for kind in kinds:
        for table, noise in zip(("table3", "table4"), plan.noises, strict=True):
            evals[(kind, table)] = eval_job(kind, noise, out / "models" / kind, True)
        if scenarios:  # the spread over noise on fixed scenarios, at Table 4's noise
            evals[(kind, "spread")] = eval_job(kind, plan.noises[1], out / "models" / kind,
                                               False, repeat=repeats)
    curve_k: list[int] = []
    if "abnet-sc" in trained:
        sc = trained["abnet-sc"]
        folder = out / "models" / "abnet-sc" / "curve"
        for k in plan.curve_heads:
            if k > sc.members:
                continue
            curve_k.append(k)
            if k == sc.members:  # the whole model under Table 4's noise: Table 4's own run
                continue
            (folder / f"heads{k}").mkdir(parents=True, exist_ok=True)
            idx = _curve_index(k, trained["abnet"].members, sc.members)
            evals[("curve", str(k))] = eval_job(
                "abnet-sc", plan.noises[1], folder / f"heads{k}", False, heads=idx, curve=idx)
    results: dict[tuple[str, str], dict[str, Any]] = {}
    t_eval = time.perf_counter()
    for done in run_jobs(_eval_job, [{**job, "id": name} for name, job in evals.items()],
                      workers):
        results[done["id"]] = done
        m = done["metrics"]
        what, table = done["id"]
        if what == "curve":
            say(f"head scaling {table} heads: u1 unc. {m['u1_uncertainty']:.3f}, u2 unc. "
                f"{m['u2_uncertainty']:.3f}, crash {m['crash_rate']:.0%}")
        elif table == "spread":
            say(f"{DRIVING_MODELS[what][0]} noise spread at noise {m['noise']:g} ({scenarios} "
                f"scenarios x {repeats}): u1 {m['u1_noise_spread']:.3f}, u2 "
                f"{m['u2_noise_spread']:.3f} ({m['seconds']:.0f} s)")
        else:
            say(f"{DRIVING_MODELS[what][0]} noise {m['noise']:g}: crash {m['crash_rate']:.0%}, "
                f"pass {m['pass_rate']:.0%}, SAFETY {m['safety']:.3f}, CONSER. "
                f"{m['conservativeness_mean']:.3f}, u unc. "
                f"{m['u1_uncertainty']:.3f}/{m['u2_uncertainty']:.3f} ({m['seconds']:.0f} s)")
    eval_wall = time.perf_counter() - t_eval
    tables: dict[str, dict[str, dict[str, Any]]] = {"table3": {}, "table4": {}}
    rollouts: dict[str, dict[str, np.ndarray]] = {}
    for kind in kinds:
        label = DRIVING_MODELS[kind][0]
        for table in ("table3", "table4"):
            done = results[(kind, table)]
            tables[table][label] = done["metrics"]
            timing[kind][f"eval_seconds_{table}"] = done["metrics"]["seconds"]
            if table == "table3":
                rollouts[label] = done["roll"]
        if scenarios:
            spread = results[(kind, "spread")]["metrics"]
            tables["table4"][label] = {**tables["table4"][label],
                                       **{k: spread[k] for k in SPREAD_KEYS}}
            timing[kind]["eval_seconds_spread"] = spread["seconds"]
    whole = trained["abnet-sc"].members if "abnet-sc" in trained else None
    curve = [{"heads": k, **{m: results[("abnet-sc", "table4") if k == whole
                                        else ("curve", str(k))]["metrics"][m]
                             for m in DRIVING_KEYS}}
             for k in curve_k]

    # ----------------------------------------------------------------- outputs
    process = _process(shared, tables)

    def title(number: int, noise: float) -> str:
        what = f"image noise {noise:g}"
        return f"Table {number} ({what}, {process})" if noise else f"Table {number} ({what})"

    text = "\n\n".join([
        format_driving_table(title(3, plan.noises[0]), tables["table3"],
                             BENCHMARKS["driving"].paper["table3"]),
        format_driving_table(title(4, plan.noises[1]), tables["table4"],
                             BENCHMARKS["driving"].paper["table4"]),
        *([format_r2_table(target_r2, len(val_episodes))] if target_r2 else []),
    ])
    print(text)
    atomic_write_text(out / "tables.md", text + "\n")
    figures = _figures(out / "figures", dataset, rollouts, curve, trained)
    summary = {
        "task": "driving", "quick": quick, "plan": asdict(plan), "reductions": notes,
        "data": str(root), "data_seconds": data_seconds, "noise_process": process,
        "noise_spread": None if not scenarios else {
            "scenarios": scenarios, "repeats": repeats, "noise": plan.noises[1],
            "seed": seed + 1},
        "tables": tables,
        "paper": BENCHMARKS["driving"].paper, "head_scaling": curve, "target_r2": target_r2,
        "timing": timing,
        "workers": workers, "train_wall_seconds": train_wall, "eval_wall_seconds": eval_wall,
        "figures": figures, "seconds": time.perf_counter() - started,
    }
    atomic_write_text(out / "results.json", json.dumps(summary, indent=2, default=str) + "\n")
    say(f"wrote {out / 'results.json'}, {out / 'tables.md'} and {len(figures)} figures "
        f"({summary['seconds']:.0f} s)")
    return summary


def control_profiles(controls: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray]:
    """Control profiles of closed-loop runs and their spread over runs (the paper's Fig. 9).

    Runs with a non-finite control (diverged) are left out; the spread is the standard
    deviation over runs (population, as the ``u_i`` UNCERTAINTY, which is its mean over time).

    Args:
        controls: ``(T, N, 2)`` applied controls of ``N`` runs.
        dt: control period [s].

    Returns:
        ``t`` ``(T,)`` [s], ``mean`` ``(T, 2)`` and ``std`` ``(T, 2)`` over the runs (NaN
        where every run diverged).
    """
    controls = np.asarray(controls, dtype=np.float64)
    if controls.ndim != 3 or controls.shape[-1] != 2:
        raise ValueError(f"controls must have shape (T, N, 2), got {controls.shape}")
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    t = np.arange(controls.shape[0]) * float(dt)
    finite = np.isfinite(controls).all(axis=(0, 2))
    if not finite.any():
        nan = np.full((controls.shape[0], 2), np.nan)
        return t, nan, nan.copy()
    kept = controls[:, finite]
    return t, kept.mean(axis=1), kept.std(axis=1)


def controls_figure(rollouts: dict[str, dict[str, np.ndarray]], dt: float) -> Any:
    """Fig. 9: ``u1`` and ``u2`` over time per model, mean line and mean ± std band over runs.

    Args:
        rollouts: ``{label: {"controls": (T, N, 2), ...}}``.
        dt: control period [s].

    Returns:
        A matplotlib figure with two axes (``u1``, ``u2``); on each, per model in the order
        of ``rollouts``, one line (the mean) and one band (``fill_between`` of mean ± std).
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), layout="constrained")
    for label, roll in rollouts.items():
        t, mean, std = control_profiles(roll["controls"], dt)
        for i, ax in enumerate(axes):
            (line,) = ax.plot(t, mean[:, i], label=label, lw=1)
            ax.fill_between(t, mean[:, i] - std[:, i], mean[:, i] + std[:, i],
                            color=line.get_color(), alpha=0.15, lw=0)
    axes[0].set_ylabel("u1 acceleration [m/s²]")
    axes[1].set_ylabel("u2 steering rate [rad/s]")
    for ax in axes:
        ax.set_xlabel("t [s]")
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle("control profiles: mean ± std over runs (Fig. 9)")
    return fig


def attention_columns(regions: tuple[str, ...] | list[str],
                      camera: Camera | None = None) -> list[tuple[str, int, int]]:
    """Image columns ``[first, last + 1)`` of each attention region (Fig. 8).

    Args:
        regions: names of :data:`abnet.models.REGIONS` (repeats dropped).
        camera: the models' camera (default :class:`abnet.envs.driving.Camera`).

    Returns:
        ``[(region, first, stop), ...]`` in the order of ``regions``; a region with no
        column in the image is left out.
    """
    names = list(dict.fromkeys(regions))
    masks = attention_masks(camera, regions=names)[:, 0] > 0  # (R, W): one row suffices
    out = []
    for name, cols in zip(names, masks, strict=True):
        idx = torch.nonzero(cols).squeeze(1)
        if idx.numel():
            out.append((name, int(idx[0]), int(idx[-1]) + 1))
    return out


def attention_figure(frames: np.ndarray, bands: list[tuple[str, int, int]],
                     steps: list[int], title: str) -> Any:
    """Sample frames with the attention regions of ABNet-att drawn as column bands.

    Each region (``"full"`` excepted: the whole frame) is a translucent rectangle over its
    columns in a horizontal lane of its own, so overlapping regions stay visible.

    Args:
        frames: ``(K, 3, H, W)`` in ``[0, 1]``.
        bands: :func:`attention_columns` of the regions.
        steps: the time step of each frame (titles).
        title: figure title.

    Returns:
        A matplotlib figure, one row per frame.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    shown = [b for b in bands if b[0] != "full"]
    k, _, h, w = frames.shape
    fig, axes = plt.subplots(k, 1, figsize=(7, 2.3 * k), squeeze=False, layout="constrained")
    colours = plt.get_cmap("tab10")
    for ax, frame, step in zip(axes[:, 0], frames, steps, strict=True):
        ax.imshow(np.transpose(frame, (1, 2, 0)), extent=(-0.5, w - 0.5, h - 0.5, -0.5))
        lane = h / max(len(shown), 1)
        for j, (name, first, stop) in enumerate(shown):
            ax.add_patch(Rectangle((first - 0.5, j * lane - 0.5), stop - first, lane,
                                   facecolor=colours(j), edgecolor=colours(j), alpha=0.35,
                                   label=name.replace("_", " ")))
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(f"step {step}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if shown:
        axes[0, 0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def _figures(folder: Path, data: DrivingDataset, rollouts: dict[str, dict[str, np.ndarray]],
             curve: list[dict[str, Any]], trained: dict[str, Any]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..envs.driving import save_gif

    folder.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    dt = DrivingConfig().dt

    def save(fig: Any, name: str) -> None:
        path = folder / name
        # through a temporary file: a link planted under the name is replaced, not followed
        atomic_write(path, lambda handle: fig.savefig(handle, format="png", dpi=110,
                                                      bbox_inches="tight"))
        plt.close(fig)
        written.append(str(path))

    labels = list(rollouts)
    if labels:
        cols = 3
        rows = -(-len(labels) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False,
                                 layout="constrained")
        for ax, label in zip(axes.flat, labels, strict=False):
            r = rollouts[label]
            s = r["states"][..., 0] - r["obstacle"][None, :, 0]
            d = r["states"][..., 1] - r["obstacle"][None, :, 1]
            ax.plot(s, d, lw=0.6, alpha=0.6)
            ax.add_patch(plt.Circle((0, 0), 2.0, color="k", alpha=0.3))
            ax.set_xlim(-40, 25)
            ax.set_ylim(-5, 5)
            ax.set_title(label)
            ax.set_xlabel("s - s0 [m]")
            ax.set_ylabel("d - d0 [m]")
        for ax in list(axes.flat)[len(labels):]:
            ax.axis("off")
        fig.suptitle("closed-loop trajectories relative to the obstacle (disc: b < 0)")
        save(fig, "trajectories.png")
        save(controls_figure(rollouts, dt), "controls.png")

    frame = data.render(torch.tensor([min(20, len(data) - 1)]))[0]
    masks = attention_masks()
    fig, axes = plt.subplots(2, 3, figsize=(12, 3.4))
    names = ("full image", "left-most part", "left lane boundary", "lane centre",
             "right lane boundary", "right-most part")
    for ax, mask, name in zip(axes.flat, masks, names, strict=True):
        ax.imshow((frame * mask).permute(1, 2, 0).numpy())
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    fig.suptitle("ABNet-att attention images (Fig. 8)")
    save(fig, "attention.png")

    # Attention regions of ABNet-att on frames of its own closed-loop run (else training
    # frames), drawn where its heads look.
    att = trained.get("abnet-att")
    regions = att.config.regions if att is not None else REGIONS
    camera = Camera(**att.config.camera) if att is not None and att.config.camera else None
    roll = rollouts.get(DRIVING_MODELS["abnet-att"][0], {})
    if "frames" in roll and len(roll["frames"]):
        run_frames = roll["frames"]
        steps = sorted({0, len(run_frames) // 3, 2 * len(run_frames) // 3})
        shown, source = run_frames[steps], "ABNet-att closed-loop run 0"
    else:
        steps = sorted({0, (len(data) - 1) // 2, len(data) - 1})
        shown, source = data.render(torch.tensor(steps)).numpy(), "training frames"
    trunk = getattr(att.config, "trunk", "per_head") if att is not None else "per_head"
    how = ("one shared CNN, each head max-pools the feature-map columns of its band"
           if trunk == "shared" else "each head's CNN sees only the columns of its band")
    save(attention_figure(shown, attention_columns(regions, camera), steps,
                          f"ABNet-att attention regions ({how}); {source}"),
         "attention_bands.png")

    idx = torch.linspace(0, len(data) - 1, 6).long()
    frames = data.render(idx)
    fig, axes = plt.subplots(2, 3, figsize=(12, 3.4))
    for ax, f, i in zip(axes.flat, frames, idx.tolist(), strict=True):
        ax.imshow(f.permute(1, 2, 0).numpy())
        ax.set_title(f"training frame {i}", fontsize=9)
        ax.axis("off")
    save(fig, "sample_frames.png")

    if curve:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        h = [p["heads"] for p in curve]
        ax.plot(h, [p["u1_uncertainty"] for p in curve], "o-", label="u1 uncertainty")
        ax.plot(h, [p["u2_uncertainty"] for p in curve], "s-", label="u2 uncertainty")
        ax.set_xscale("log")
        ax.set_xlabel("heads (sub-ABNets of ABNet-sc)")
        ax.set_ylabel("mean over t of std over runs")
        ax.legend()
        save(fig, "head_scaling.png")

    gif_label = next((lab for lab in ("ABNet-sc", "ABNet", "BNet") if lab in rollouts), None)
    if gif_label is not None and "frames" in rollouts[gif_label]:
        path = folder / f"closed_loop_{gif_label.lower()}.gif"
        frames = torch.from_numpy(rollouts[gif_label]["frames"])
        atomic_write(path, lambda handle: save_gif(frames, handle, fps=10, scale=3))
        written.append(str(path))
    return written
