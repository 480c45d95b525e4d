"""The sampled-data gap of the safety filter: does a control held for dt keep b >= 0?

The filter's guarantee is Theorem 3.1's, in continuous time. A simulator holds the filtered
control for one sampling interval dt, so the HOCBF condition is met at the samples only.
This script drives batches of robots with adversarial and random nominal controls through
``SafetyFilter.from_env`` and counts the runs whose barrier goes below zero between samples
(the env's RK4 sub-steps), for several dt and penalties.

    python experiments/filter_discrete.py              # writes docs/results/filter_discrete.json
    python experiments/filter_discrete.py --runs 100   # quicker
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from abnet.cbf import HOCBF, SafetyConstraint, SafetyFilter
from abnet.envs import Manipulator, Robot2D


def robot_starts(env: Robot2D, runs: int, gen: torch.Generator) -> torch.Tensor:
    """Unicycle states around the obstacle, inside every set psi_i >= 0 (for p = 1)."""
    (ox, oy, r), = env.obstacles
    keep = []
    while sum(k.shape[0] for k in keep) < runs:
        n = 4 * runs
        ang = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
        dist = r + 1 + 20 * torch.rand(n, generator=gen, dtype=torch.float64)
        th = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
        v = 4 * torch.rand(n, generator=gen, dtype=torch.float64)
        x = torch.stack([ox + dist * torch.cos(ang), oy + dist * torch.sin(ang), th, v], -1)
        _, info = SafetyFilter.from_env(env)(x, torch.zeros(n, 2, dtype=torch.float64))
        keep.append(x[info.certificate.psi[:, 0, 1] >= 0])
    return torch.cat(keep)[:runs]


def robot_aggressive(env: Robot2D, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Turn towards the obstacle's centre and accelerate as hard as allowed."""
    (ox, oy, _), = env.obstacles
    want = torch.atan2(oy - x[:, 1], ox - x[:, 0])
    err = torch.remainder(want - x[:, 2] + math.pi, 2 * math.pi) - math.pi
    w_max, a_max = env.u_max
    return torch.stack([(4 * err).clamp(-w_max, w_max), torch.full_like(err, a_max)], -1)


def random_controls(env, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Controls drawn uniformly from the env's box at every step."""
    lo, hi = env.control_bounds
    r = torch.rand(x.shape[0], lo.numel(), generator=gen, dtype=torch.float64)
    return lo + (hi - lo) * r


def manipulator_aggressive(env: Manipulator, x: torch.Tensor, gen: torch.Generator):
    """Full joint acceleration, one sign per run for the whole run."""
    lo, hi = env.control_bounds
    sign = (torch.arange(x.shape[0]) % 2).to(torch.float64).unsqueeze(-1)
    return lo + (hi - lo) * sign


def run(env, starts, policy, filt, steps: int, substeps: int, seed: int) -> dict:
    """One batch of runs; the barrier is read at every RK4 sub-step."""
    gen = torch.Generator().manual_seed(seed)
    x = starts.clone()
    low = torch.full((x.shape[0],), math.inf, dtype=torch.float64)
    relaxed = interventions = fallbacks = 0
    for _ in range(steps):
        u_nom = policy(env, x, gen)
        if filt is None:
            u = u_nom
        else:
            u, info = filt(x, u_nom)
            relaxed += int(info.relaxed.sum())
            interventions += int(info.intervened.sum())
            fallbacks += int(info.fallback.sum())
        x, step = env.step(x, u, substeps=substeps)
        low = torch.minimum(low, step.min_barrier.amin(-1))
    return {
        "runs": int(x.shape[0]), "violating_runs": int((low < 0).sum()),
        "min_barrier": float(low.min()), "relaxed_steps": relaxed,
        "intervened_steps": interventions, "fallback_steps": fallbacks,
    }


def speed_limited(env: Manipulator, penalties: float, w_max: float, margin: float
                  ) -> SafetyFilter:
    """The manipulator's filter plus joint-speed limits |ω_k| <= w_max (relative degree 1)."""
    limits = [SafetyConstraint(lambda x, k=k: w_max**2 - x[..., k] ** 2, relative_degree=1,
                               name=f"speed{k}") for k in (1, 3)]
    lo, hi = env.control_bounds
    return SafetyFilter(HOCBF(env.system, [*env.constraints, *limits], u_min=lo, u_max=hi),
                        penalties, margin=margin)


# (env, dt, penalties, filter, margin δ): the settings measured
CASES = [("robot2d", 0.1, 1.0, "env", 0.0), ("robot2d", 0.1, 5.0, "env", 0.0),
         ("robot2d", 0.5, 1.0, "env", 0.0), ("robot2d", 0.5, 1.0, "env", 1.0),
         ("robot2d", 0.5, 5.0, "env", 0.0),
         ("manipulator", 0.1, 1.0, "env", 0.0),
         ("manipulator", 0.1, 1.0, "speed limit 1 rad/s", 0.0),
         ("manipulator", 0.1, 1.0, "speed limit 1 rad/s", 0.01),
         ("manipulator", 0.5, 1.0, "speed limit 1 rad/s", 0.01)]


def table(record: dict) -> str:
    """The Markdown table of a results record (docs/safety_filter.md)."""
    lines = ["| env | dt (s) | penalties | filter | margin δ | nominal control | runs with b < 0 | "
             "min b | relaxed steps |", "|---|---|---|---|---|---|---|---|---|"]
    for r in record["rows"]:
        kind = ("none" if not r["filtered"] else
                "HOCBF" if r["filter"] == "env" else f"HOCBF + {r['filter']}")
        delta = f"{r['margin']:g}" if r["filtered"] else ""
        lines.append(f"| {r['env']} | {r['dt']} | {r['penalties']:g} | {kind} | {delta} | "
                     f"{r['policy']} | "
                     f"{r['violating_runs']} / {r['runs']} | {r['min_barrier']:.3g} | "
                     f"{r['relaxed_steps']} |")
    return "\n".join(lines)


def main() -> None:
    """Run every case, or print the table of a results file (``--table``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=500)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("docs/results/filter_discrete.json"))
    parser.add_argument("--table", action="store_true",
                        help="print the Markdown table of --out and stop")
    args = parser.parse_args()
    if args.table:
        print(table(json.loads(args.out.read_text())))
        return
    rows = []
    t0 = time.perf_counter()
    unfiltered = set()
    for name, dt, penalties, kind, margin in CASES:
        env = Robot2D(dt=dt) if name == "robot2d" else Manipulator(dt=dt)
        gen = torch.Generator().manual_seed(args.seed)
        starts = (robot_starts(env, args.runs, gen) if name == "robot2d"
                  else env.initial_state(args.runs, generator=gen))
        filt = (SafetyFilter.from_env(env, penalties, margin=margin) if kind == "env"
                else speed_limited(env, penalties, 1.0, margin))
        policies = {"aggressive": robot_aggressive if name == "robot2d"
                    else manipulator_aggressive, "random": random_controls}
        for pname, policy in policies.items():
            for filtered in (False, True):
                if not filtered and (name, dt, pname) in unfiltered:
                    continue  # the same unfiltered runs as a row above
                if not filtered:
                    unfiltered.add((name, dt, pname))
                row = run(env, starts, policy, filt if filtered else None, args.steps, 10,
                          args.seed)
                row.update(env=name, dt=dt, penalties=penalties, filter=kind, margin=margin,
                           policy=pname, filtered=filtered)
                rows.append(row)
                print(f"{name:11s} dt={dt:<4} p={penalties:<4} {kind:20s} d={margin:<5} "
                      f"{pname:10s} "
                      f"filter={'on ' if filtered else 'off'} violating "
                      f"{row['violating_runs']:4d}/{row['runs']} min b "
                      f"{row['min_barrier']:9.4g} relaxed {row['relaxed_steps']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    record = {"command": "python experiments/filter_discrete.py", "runs": args.runs,
              "steps": args.steps, "seed": args.seed, "substeps": 10,
              "seconds": round(time.perf_counter() - t0, 1), "rows": rows}
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out} ({record['seconds']} s)")


if __name__ == "__main__":
    main()
