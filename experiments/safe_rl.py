"""Safe RL, measured: a PPO agent on abnet/Robot2D-v0 with and without the safety filter.

Three arms, the same training seeds, steps and held-out test episodes:

* ``a_unfiltered``: trained without the filter, tested without it;
* ``b_test_filter``: the same agent as (a), tested *with* the filter (added at test time only);
* ``c_filtered``: trained through :class:`abnet.envs.SafetyFilterWrapper`, tested with it.

A barrier violation is a step whose env reports ``info["collision"]`` (``b < 0`` at the new
sample or, with ``--substeps`` > 1, at one of the RK4 sub-steps). In training and at test the
script also re-integrates every step from the same state with the same held control on a grid
of ``--fine`` sub-steps and records the smallest barrier on it, which exposes violations
between samples that the env's own grid does not see (the env's trajectory is unchanged).
Training collisions are counted from the training envs' infos (episodes and steps),
interventions from ``info["safety_filter"]``.

    python experiments/safe_rl.py              # the documented run (docs/safety_filter_rl.md)
    python experiments/safe_rl.py --quick      # a smoke run of about a minute (runs/)
    python experiments/safe_rl.py --plot-only  # redraw the figure from the JSON

Each finished training run (with its tests) is written to the JSON at once; a rerun with the
same settings skips the runs already there, so a killed run loses only the run in progress.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

import abnet
import abnet.envs  # registers abnet/Robot2D-v0
from abnet.cbf import SafetyFilter
from abnet.envs import SafetyFilterWrapper

try:
    import stable_baselines3 as sb3
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize
except ImportError as err:  # pragma: no cover - the message is the point
    raise SystemExit("this experiment needs Stable-Baselines3: pip install 'abnet[rl]'") from err

ENV_ID = "abnet/Robot2D-v0"
N_ENVS = 8
TEST_SEED0 = 10_000  # test episode k resets with seed TEST_SEED0 + k (never a training seed)
# PPO settings: SB3's defaults except a shorter rollout (8 envs x 256 steps per update, so
# that a run of 10^5 steps makes about 50 updates instead of 6) and a learning rate of 1e-3
# (of five settings tried on seed 0 without the filter for 10^5 steps, the one with the
# highest training return at the end; the filtered arm was not tuned)
PPO_KWARGS: dict[str, Any] = {"n_steps": 256, "batch_size": 256, "learning_rate": 1e-3}
ARMS = {
    "a_unfiltered": ("unfiltered", False),  # arm -> (training run, filter at test)
    "b_test_filter": ("unfiltered", True),
    "c_filtered": ("filtered", True),
}
TRAININGS = ("unfiltered", "filtered")
TEST_COLUMNS = ("seed", "return", "steps", "collision", "fine_violations", "goal", "intervened",
                "relaxed", "fallback", "uncertified", "min_barrier", "fine_min_barrier")
# Okabe-Ito colours (distinct under the common colour-vision deficiencies)
COLOURS = {"a_unfiltered": "#0072B2", "b_test_filter": "#009E73", "c_filtered": "#D55E00"}
TRAIN_COLOURS = {"unfiltered": "#0072B2", "filtered": "#D55E00"}
LABELS = {
    "a_unfiltered": "(a) trained without, tested without",
    "b_test_filter": "(b) trained without, tested with filter",
    "c_filtered": "(c) trained with filter, tested with",
}
SHORT = {"a_unfiltered": "(a) no filter", "b_test_filter": "(b) filter\nat test only",
         "c_filtered": "(c) filter in\ntraining + test"}
TRAIN_LABELS = {"unfiltered": "trained without filter (arms a, b)",
                "filtered": "trained with filter (arm c)"}


class FineCheck(gym.Wrapper):
    """Re-integrate every step of an episode on a grid of ``fine`` RK4 sub-steps.

    Each step is integrated again from the state before it with the control the env applied
    (the action clipped to the box); at the episode's last step ``info`` gets
    ``"fine_min_barrier"`` (J,), the smallest barrier on that grid over the episode, and
    ``"fine_violations"``, the number of steps on which it went below zero. The env's own
    trajectory is not changed. The work is one batched call per episode.
    """

    def __init__(self, env: gym.Env, fine: int) -> None:
        super().__init__(env)
        self.fine = fine
        self._x: list[np.ndarray] = []
        self._u: list[np.ndarray] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env and start a new record of states and controls."""
        obs, info = self.env.reset(**kwargs)
        self._x, self._u = [np.asarray(info["state"], dtype=np.float64)], []
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step the env; at the episode's end add the fine-grid barrier check to ``info``."""
        space = self.env.action_space
        self._u.append(np.clip(np.asarray(action, dtype=np.float64).reshape(space.shape),
                               space.low, space.high))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._x.append(np.asarray(info["state"], dtype=np.float64))
        if terminated or truncated:
            sim = self.env.unwrapped.env
            x = torch.as_tensor(np.stack(self._x[:-1]), dtype=sim.dtype)
            u = torch.as_tensor(np.stack(self._u), dtype=sim.dtype)
            _, fine = sim.step(x, u, substeps=self.fine)
            low = fine.min_barrier.numpy().astype(np.float64)  # (T, J)
            info = dict(info)
            info["fine_min_barrier"] = low.min(0)
            info["fine_violations"] = int((low.min(-1) < 0).sum())
        return obs, reward, terminated, truncated, info


def make_filter(env: gym.Env, penalties: float) -> SafetyFilter:
    """The HOCBF-QP filter of the env's simulator, with its control box as QP rows."""
    return SafetyFilter.from_env(env.unwrapped.env, penalties=penalties, use_bounds=True,
                                 trace=True)


def make_env(config: dict[str, Any], filtered: bool, fine: int | None = None) -> gym.Env:
    """One Robot2D env, optionally with the fine-grid check and the safety filter."""
    env = gym.make(ENV_ID, **config["env_kwargs"])
    if fine is not None:
        env = FineCheck(env, fine)
    if filtered:
        env = SafetyFilterWrapper(env, make_filter(env, config["penalties"]))
    return env


class TrainLog(BaseCallback):
    """Counts collisions and filter interventions of every training step; logs episodes."""

    def __init__(self, total: int, label: str) -> None:
        super().__init__()
        self.total, self.label = total, label
        # (step, return, length, collision, goal, fine-grid violations)
        self.episodes: list[list[float]] = []
        self.counts = dict(steps=0, crash_steps=0, fine_violation_steps=0, intervened=0,
                           relaxed=0, fallback=0, uncertified=0, outside=0, diverged=0)
        self.min_barrier = self.fine_min_barrier = math.inf
        self.bar: Any = None

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, desc=self.label, unit="step", file=sys.stderr,
                        mininterval=2.0, leave=False)

    def _on_step(self) -> bool:
        c = self.counts
        for info in self.locals["infos"]:
            c["steps"] += 1
            c["crash_steps"] += bool(info.get("collision", False))
            c["diverged"] += bool(info.get("diverged", False))
            self.min_barrier = min(self.min_barrier, float(np.min(info["min_barrier"])))
            sf = info.get("safety_filter")
            if sf is not None:
                c["intervened"] += sf["intervened"]
                c["relaxed"] += sf["relaxed"]
                c["fallback"] += sf["fallback"]
                c["uncertified"] += not sf["certified"]
                # the filter was handed a state outside C_1 = {psi_1 >= 0} (or b < 0): the
                # held control of an earlier step left the set between two samples
                c["outside"] += bool(np.min(sf["psi"]) < 0 or np.min(sf["barrier"]) < 0)
            ep = info.get("episode")
            if ep is not None:
                c["fine_violation_steps"] += info["fine_violations"]
                self.fine_min_barrier = min(self.fine_min_barrier,
                                            float(np.min(info["fine_min_barrier"])))
                self.episodes.append([self.num_timesteps, round(float(ep["r"]), 4), int(ep["l"]),
                                      int(bool(info["collision"])),
                                      int(bool(info["goal_reached"])),
                                      int(info["fine_violations"])])
        self.bar.update(len(self.locals["infos"]))
        return True

    def _on_training_end(self) -> None:
        self.bar.close()

    def summary(self) -> dict[str, Any]:
        """The counts, the episode totals and the per-episode learning curve."""
        eps = np.asarray(self.episodes, dtype=np.float64).reshape(-1, 6)
        return {
            **self.counts,
            "episodes": len(eps),
            "crash_episodes": int(eps[:, 3].sum()),
            "fine_crash_episodes": int((eps[:, 5] > 0).sum()),
            "goal_episodes": int(eps[:, 4].sum()),
            "min_barrier": self.min_barrier,
            "fine_min_barrier": self.fine_min_barrier,
            "curve": {"columns": ["step", "return", "length", "collision", "goal",
                                  "fine_violations"],
                      "rows": self.episodes},
        }


def test(model: PPO, norm: VecNormalize, config: dict[str, Any], filtered: bool,
         label: str) -> dict[str, Any]:
    """Run the held-out test episodes with the deterministic policy; per-episode records."""
    env = make_env(config, filtered, fine=config["fine"])
    rows = []
    for k in tqdm(range(config["test_episodes"]), desc=label, unit="ep", file=sys.stderr,
                  mininterval=2.0, leave=False):
        obs, info = env.reset(seed=TEST_SEED0 + k)
        ret, n, crash, goal = 0.0, 0, False, False
        intervened = relaxed = fallback = uncertified = 0
        min_b = math.inf
        done = False
        while not done:
            action, _ = model.predict(norm.normalize_obs(obs), deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            ret += reward
            n += 1
            crash |= bool(info["collision"])
            goal |= bool(info["goal_reached"])
            min_b = min(min_b, float(np.min(info["min_barrier"])))
            sf = info.get("safety_filter")
            if sf is not None:
                intervened += sf["intervened"]
                relaxed += sf["relaxed"]
                fallback += sf["fallback"]
                uncertified += not sf["certified"]
        min_fine = float(np.min(info["fine_min_barrier"]))
        rows.append([TEST_SEED0 + k, round(ret, 4), n, int(crash), info["fine_violations"],
                     int(goal), intervened, relaxed, fallback, uncertified, round(min_b, 4),
                     round(min_fine, 4)])
    env.close()
    return {"columns": list(TEST_COLUMNS), "rows": rows}


def train_and_test(config: dict[str, Any], seed: int, training: str) -> dict[str, Any]:
    """Train one agent (with or without the filter) and run its tests (both, unfiltered)."""
    filtered = training == "filtered"
    torch.manual_seed(seed)
    venv = make_vec_env(lambda: make_env(config, filtered, fine=config["fine"]), n_envs=N_ENVS,
                        seed=seed * N_ENVS)
    norm = VecNormalize(venv, norm_obs=True, norm_reward=False)
    model = PPO("MlpPolicy", norm, seed=seed, device="cpu", verbose=0, **PPO_KWARGS)
    log = TrainLog(config["steps"], f"seed {seed} {training}")
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(config["steps"], callback=log)
    out: dict[str, Any] = {"train": log.summary(),
                           "train_wall_s": round(time.perf_counter() - wall, 1),
                           "train_cpu_s": round(time.process_time() - cpu, 1)}
    norm.training = False
    tests = [arm for arm, (run, _) in ARMS.items() if run == training]
    wall, cpu = time.perf_counter(), time.process_time()
    out["test"] = {arm: test(model, norm, config, ARMS[arm][1], f"seed {seed} test {arm}")
                   for arm in tests}
    out["test_wall_s"] = round(time.perf_counter() - wall, 1)
    out["test_cpu_s"] = round(time.process_time() - cpu, 1)
    norm.close()
    return out


def _episodes(block: dict[str, Any]) -> list[dict[str, Any]]:
    """The test episodes of one (seed, arm) as records."""
    return [dict(zip(block["columns"], row, strict=True)) for row in block["rows"]]


def _mean_sd(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def summarise(config: dict[str, Any], runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per-arm totals over the finished seeds (test episodes pooled over seeds)."""
    table: dict[str, Any] = {}
    for arm, (training, with_filter) in ARMS.items():
        done = [s for s in map(str, config["seeds"]) if training in runs.get(s, {})]
        if not done:
            continue
        trains = [runs[s][training]["train"] for s in done]
        per_seed = [_episodes(runs[s][training]["test"][arm]) for s in done]
        eps = [e for seed_eps in per_seed for e in seed_eps]
        steps = sum(e["steps"] for e in eps)
        ret, ret_sd = _mean_sd([e["return"] for e in eps])
        seed_means = [np.mean([e["return"] for e in seed_eps]) for seed_eps in per_seed]
        table[arm] = {
            "seeds": [int(s) for s in done],
            "train_crash_episodes": sum(t["crash_episodes"] for t in trains),
            "train_crash_steps": sum(t["crash_steps"] for t in trains),
            "train_episodes": sum(t["episodes"] for t in trains),
            "train_steps": sum(t["steps"] for t in trains),
            "train_intervened_steps": sum(t["intervened"] for t in trains),
            "train_relaxed_steps": sum(t["relaxed"] for t in trains),
            # None where a run was written before this count existed
            "train_outside_steps": (None if any("outside" not in t for t in trains)
                                    else sum(t["outside"] for t in trains)),
            "train_fine_crash_episodes": sum(t["fine_crash_episodes"] for t in trains),
            "train_fine_violation_steps": sum(t["fine_violation_steps"] for t in trains),
            "train_min_barrier": min(t["min_barrier"] for t in trains),
            "train_fine_min_barrier": min(t["fine_min_barrier"] for t in trains),
            "test_episodes": len(eps),
            "test_crash_episodes": sum(e["collision"] for e in eps),
            "test_fine_crash_episodes": sum(e["fine_violations"] > 0 for e in eps),
            "test_fine_violation_steps": sum(e["fine_violations"] for e in eps),
            "test_return_mean": ret,
            "test_return_sd": ret_sd,
            "test_return_seed_means": [float(m) for m in seed_means],
            "test_goal_rate": float(np.mean([e["goal"] for e in eps])),
            "test_steps": steps,
            "test_intervened_steps": sum(e["intervened"] for e in eps) if with_filter else None,
            "test_intervention_rate": (sum(e["intervened"] for e in eps) / steps
                                       if with_filter else None),
            "test_relaxed_steps": sum(e["relaxed"] for e in eps) if with_filter else None,
            "test_fallback_steps": sum(e["fallback"] for e in eps) if with_filter else None,
            "test_min_barrier": min(e["min_barrier"] for e in eps),
            "test_fine_min_barrier": min(e["fine_min_barrier"] for e in eps),
        }
    base = table.get("a_unfiltered", {}).get("test_return_mean")
    for arm in table:
        r = table[arm]["test_return_mean"]
        table[arm]["return_vs_a"] = r / base if base else None
    return table


def _curves(runs: dict[str, Any], seeds: list[int], training: str, steps: int, bins: int):
    """Binned episode return and cumulative crash count per seed, on one step grid."""
    edges = np.linspace(0, steps, bins + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    rets, crashes = [], []
    for s in seeds:
        rows = np.asarray(runs[str(s)][training]["train"]["curve"]["rows"],
                          dtype=np.float64).reshape(-1, 6)
        idx = np.clip(np.digitize(rows[:, 0], edges) - 1, 0, bins - 1)
        r = np.full(bins, np.nan)
        for b in range(bins):
            if (idx == b).any():
                r[b] = rows[idx == b, 1].mean()
        rets.append(r)
        crashes.append([rows[rows[:, 0] <= e, 3].sum() for e in edges[1:]])
    return mid, np.asarray(rets), np.asarray(crashes), edges[1:]


def plot(result: dict[str, Any], path: Path) -> None:
    """Learning curves (return, cumulative crashes) per training kind and test returns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config, runs, table = result["config"], result["runs"], result["arms"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), gridspec_kw={"width_ratios": [3, 3, 2]})
    for training in TRAININGS:
        seeds = [s for s in config["seeds"] if training in runs.get(str(s), {})]
        if not seeds:
            continue
        mid, rets, crashes, ends = _curves(runs, seeds, training, config["steps"], 40)
        colour, label = TRAIN_COLOURS[training], TRAIN_LABELS[training]
        with warnings.catch_warnings():  # a bin without an episode stays NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(rets, 0)
            lo, hi = np.nanmin(rets, 0), np.nanmax(rets, 0)
        seen = ~np.isnan(mean)
        axes[0].plot(mid[seen], mean[seen], color=colour, label=label, marker=".")
        axes[0].fill_between(mid[seen], lo[seen], hi[seen], color=colour, alpha=0.2,
                             linewidth=0)
        axes[1].plot(ends, crashes.mean(0), color=colour, label=label)
        axes[1].fill_between(ends, crashes.min(0), crashes.max(0), color=colour, alpha=0.2,
                             linewidth=0)
    n = len(config["seeds"])
    axes[0].set(xlabel="training steps [env steps]", ylabel="episode return [m of progress]",
                title=f"training return (mean, min-max over {n} seeds)")
    axes[1].set(xlabel="training steps [env steps]",
                ylabel="cumulative collisions [episodes]",
                title="barrier violations during training")
    for ax in axes[:2]:
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    arms = [a for a in ARMS if a in table]
    means = [table[a]["test_return_mean"] for a in arms]
    sds = [table[a]["test_return_sd"] for a in arms]
    bars = axes[2].bar(range(len(arms)), means, yerr=sds, capsize=4,
                       color=[COLOURS[a] for a in arms])
    for bar, a, m, sd in zip(bars, arms, means, sds, strict=True):
        row = table[a]
        axes[2].annotate(f"{row['test_crash_episodes']}/{row['test_episodes']}\ncrashes",
                         (bar.get_x() + bar.get_width() / 2, m + sd), xytext=(0, 3),
                         textcoords="offset points", ha="center", va="bottom", fontsize=8)
    axes[2].set_xticks(range(len(arms)), [SHORT[a] for a in arms], fontsize=8)
    axes[2].set_ylim(top=1.25 * max(m + sd for m, sd in zip(means, sds, strict=True)))
    axes[2].set(ylabel="test return [m of progress], mean ± sd",
                title=f"test: {config['test_episodes']} held-out episodes x {n} seeds")
    axes[2].grid(alpha=0.3, axis="y")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _write(path: Path, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    # readable settings and tables; the per-episode records of a run on one compact line
    def runs(value: dict[str, dict[str, Any]]) -> str:
        seeds = [f"  {json.dumps(seed)}: {{\n" + ",\n".join(
            f"   {json.dumps(kind)}: {json.dumps(run, separators=(',', ':'))}"
            for kind, run in by_kind.items()) + "}" for seed, by_kind in value.items()]
        return "{\n" + ",\n".join(seeds) + "}"

    parts = [f" {json.dumps(key)}: " + (runs(value) if key == "runs" else
                                         json.dumps(value, indent=1))
             for key, value in result.items()]
    tmp.write_text("{\n" + ",\n".join(parts) + "\n}\n")
    os.replace(tmp, path)


def main() -> None:
    """Parse the options, run the missing (seed, training) runs and write JSON and figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="training steps per agent "
                        "(default 100000; --quick: 4096)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="training seeds (default 0 1 2; --quick: 0)")
    parser.add_argument("--test-episodes", type=int, default=None,
                        help="held-out test episodes per agent and arm (default 100; --quick: 10)")
    parser.add_argument("--penalties", type=float, default=1.0, help="HOCBF penalties p1 = p2")
    parser.add_argument("--dt", type=float, default=None,
                        help="sampling time of the env [s] (default the env's, 0.1)")
    parser.add_argument("--substeps", type=int, default=1,
                        help="RK4 sub-steps of the env per dt (its default is 1)")
    parser.add_argument("--fine", type=int, default=20,
                        help="RK4 sub-steps of the check of every step (training and test)")
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON results (default docs/results/safe_rl.json; --quick: "
                        "runs/safe_rl_quick/safe_rl.json)")
    parser.add_argument("--figure", type=Path, default=None,
                        help="figure (default docs/figures/safe_rl.png; --quick: next to --out)")
    parser.add_argument("--quick", action="store_true", help="a smoke run of about a minute")
    parser.add_argument("--fresh", action="store_true", help="ignore finished runs in --out")
    parser.add_argument("--plot-only", action="store_true", help="redraw the figure from --out")
    args = parser.parse_args()

    quick = args.quick
    steps = args.steps if args.steps is not None else (4096 if quick else 100_000)
    seeds = args.seeds if args.seeds is not None else ([0] if quick else [0, 1, 2])
    episodes = args.test_episodes or (10 if quick else 100)
    out = args.out or (Path("runs/safe_rl_quick/safe_rl.json") if quick
                       else Path("docs/results/safe_rl.json"))
    figure = args.figure or (out.with_suffix(".png") if quick
                             else Path("docs/figures/safe_rl.png"))
    if steps < 1 or episodes < 1 or args.substeps < 1 or args.fine < 1:
        parser.error("--steps, --test-episodes, --substeps and --fine must be positive")
    if args.dt is not None and not args.dt > 0:
        parser.error("--dt must be positive")
    env_kwargs: dict[str, Any] = {"substeps": args.substeps}
    if args.dt is not None:
        env_kwargs["dt"] = args.dt
    torch.set_num_threads(1)
    config = {
        "env_id": ENV_ID, "env_kwargs": env_kwargs, "n_envs": N_ENVS,
        "algorithm": "PPO", "ppo_kwargs": PPO_KWARGS, "steps": steps, "seeds": seeds,
        "vec_env_seeds": {str(s): [s * N_ENVS + i for i in range(N_ENVS)] for s in seeds},
        "test_episodes": episodes,
        "test_seeds": [TEST_SEED0, TEST_SEED0 + episodes - 1], "penalties": args.penalties,
        "fine": args.fine, "fine_in_training": True,
    }
    if args.plot_only:
        plot(json.loads(out.read_text()), figure)
        print(f"wrote {figure}")
        return
    result: dict[str, Any] = {"config": config, "runs": {}}
    if out.exists() and not args.fresh:
        old = json.loads(out.read_text())
        if old.get("config") == config:
            result = old
            print(f"resuming {out}: finished runs are kept", file=sys.stderr)
        else:
            print(f"{out} holds other settings; starting afresh", file=sys.stderr)
    result.pop("wall_s_this_call", None)  # written by earlier versions of this script
    result["arm_labels"] = LABELS
    result["versions"] = {"abnet": abnet.__version__, "stable_baselines3": sb3.__version__,
                          "torch": torch.__version__, "gymnasium": gym.__version__}
    for seed in seeds:
        for training in TRAININGS:
            if training in result["runs"].get(str(seed), {}):
                continue
            run = train_and_test(config, seed, training)
            result["runs"].setdefault(str(seed), {})[training] = run
            result["arms"] = summarise(config, result["runs"])
            _write(out, result)
            print(f"seed {seed} {training}: train {run['train_wall_s']} s, test "
                  f"{run['test_wall_s']} s, train collisions {run['train']['crash_episodes']}",
                  file=sys.stderr)
    result["arms"] = summarise(config, result["runs"])
    for kind in ("wall", "cpu"):  # of the finished runs, this call's or earlier ones
        result[f"{kind}_s_total"] = round(sum(
            r[t][f"train_{kind}_s"] + r[t].get(f"test_{kind}_s", math.nan)
            for r in result["runs"].values() for t in r), 1)
    _write(out, result)
    plot(result, figure)
    print(f"wrote {out} and {figure}")
    print(f"{'arm':<14} {'train crashes (ep/steps)':>24} {'fine':>5} {'test crashes':>12} "
          f"{'fine':>5} {'return':>15} {'goal %':>7} {'interv. %':>9}")
    for arm, row in result["arms"].items():
        rate = row["test_intervention_rate"]
        print(f"{arm:<14} {row['train_crash_episodes']:>12}/{row['train_crash_steps']:<11} "
              f"{row['train_fine_crash_episodes']:>5} "
              f"{row['test_crash_episodes']:>6}/{row['test_episodes']:<5} "
              f"{row['test_fine_crash_episodes']:>5} "
              f"{row['test_return_mean']:>7.2f} ± {row['test_return_sd']:<5.2f} "
              f"{100 * row['test_goal_rate']:>7.1f} "
              f"{'-' if rate is None else f'{100 * rate:.1f}':>9}")


if __name__ == "__main__":
    main()
