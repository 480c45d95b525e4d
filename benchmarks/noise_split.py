"""Where an ABNet's control uncertainty comes from: the heads' inputs or the shared lower branch.

Usage::

    .venv/bin/python benchmarks/noise_split.py                      # the shipped robot policies
    .venv/bin/python benchmarks/noise_split.py pretrained:robot2d/bnet RUN/models/abnet-10 \\
        --test-data ../shared/data/robot2d/dataM_valid.mat --draws 128

An ABNet's fused control ``u = sum_k w_k u_k(z_k, p_low(z_low))`` reads the observation on two
paths: the heads' own inputs ``z_k`` (their references and top-order penalties) and the one
lower-order branch ``z_low`` that all heads share (Theorem 3.1 needs it shared). This script
holds the state fixed at every step of the test trajectory (open loop: the true states of the
reference trajectory, so that every model sees the same states) and redraws the input noise
``--draws`` times per state, with the noise on

* ``both`` paths (what the closed-loop test does),
* the ``heads`` only (the lower branch reads the clean observation),
* the ``lower`` branch only (the heads read the clean observation),

for the noise processes of the closed-loop tests: uniform 10% of the input magnitude or
Gaussian 0.1 on the normalised input, one draw per member (every head and the lower branch its
own) or one draw per step shared by the whole model (one sensor). Each cell is
``mean over states of the std over draws`` of u1 and u2 -- the form of the paper's UNCERTAINTY
(``abnet.eval.control_uncertainty``), without the closed loop's feedback. With one head (BNet)
the member draw is one draw that both paths read, as in the closed-loop test.

With ``--closed-loop RUNS`` the same split is also measured in closed loop
(``abnet.eval.evaluate``: RUNS runs from the test trajectory's start, the model's controls
applied, UNCERTAINTY as in the tables), the path without noise reading the observation of the
true state. ``both: states`` is the closed loop's spread of ``u(clean observation of x_t)``
over runs (the part that comes from runs whose states drifted apart), ``both: draw`` the
spread of ``u - u(clean)`` (the part the step's own draw adds); robot2d adds ``below``, the
share of runs that pass the obstacle below its centre (the side is a choice that noise can
flip).

Besides: ``corr``, the mean correlation between two heads' control deviations under the
heads-only noise (1 means fusing cannot cancel anything), and ``var ratio``, the fused
control's variance over the heads' mean variance (1/h for independent heads, 1 for identical
ones).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from abnet.eval import InputNoise
from abnet.train._pretrained import load_trained

DEFAULT = ("pretrained:robot2d/bnet", "pretrained:robot2d/abnet-10",
           "pretrained:robot2d/abnet-100", "pretrained:manipulator/bnet",
           "pretrained:manipulator/abnet-10")
PROCESSES = {
    "uniform, per member": InputNoise(0.1, "uniform", shared=False),
    "uniform, shared": InputNoise(0.1, "uniform", shared=True),
    "gaussian, per member": InputNoise(0.1, "gaussian", shared=False),
    "gaussian, shared": InputNoise(0.1, "gaussian", shared=True),
}
PATHS = ("both", "heads", "lower")


def _test_set(spec: str, test_data: Path | None, task: str, goal: float | None = None):
    """The reference trajectory a model is tested on (as ``abnet eval`` picks it)."""
    from abnet.data import select_test_trajectory
    from abnet.train import load_test_set
    from abnet.train._pretrained import pretrained_name, pretrained_test_set

    name = pretrained_name(spec)
    if test_data is not None:
        data = load_test_set(test_data, task)
    elif name is not None:
        data = pretrained_test_set(name)
    else:
        sys.exit(f"{spec}: --test-data is required for a checkpoint folder")
    return select_test_trajectory(data, goal)


def _controls(policy, x: torch.Tensor, z_heads: torch.Tensor, z_lower: torch.Tensor):
    """Fused control ``(N, q)`` and per-head controls ``(h, N, q)`` for given path inputs."""
    out = policy.run(x, z_heads if policy.heads > 1 else z_heads[0], z_lower=z_lower)
    members = out.members if out.members is not None else out.u.unsqueeze(0)
    return out.u, members


class _OnePath(torch.nn.Module):
    """A policy whose other input path reads the clean observation of the true state.

    ``path="heads"``: the lower branch reads the clean observation; ``"lower"``: the heads do;
    ``"both"``: the policy as it is. Called as ``policy(x, z)`` by the closed-loop test with
    ``z`` of shape ``(input_copies, N, d)``.
    """

    def __init__(self, policy, env, goal: torch.Tensor, stats, path: str) -> None:
        super().__init__()
        self.policy, self.env, self.goal, self.stats, self.path = policy, env, goal, stats, path
        self.clean_controls: list[torch.Tensor] = []  # u(clean observation of x_t) per step

    @property
    def input_copies(self) -> int:
        return int(self.policy.input_copies)

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        h = self.policy.heads
        heads, lower = _paths(z, h)
        xe = x.to(self.env.dtype)
        obs = self.env.observation(xe, self.goal.to(self.env.dtype).expand(x.shape[0], -1))
        mean, std = self.stats.mean.to(xe.dtype), self.stats.std.to(xe.dtype)
        clean = ((obs - mean) / std).to(z.dtype)
        if self.path == "heads":
            lower = clean
        elif self.path == "lower":
            heads = clean.expand(h, -1, -1)
        self.clean_controls.append(_controls(self.policy, x, clean.expand(h, -1, -1), clean)[0])
        return _controls(self.policy, x, heads, lower)[0]


def _paths(noisy: torch.Tensor, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Split ``(copies, N, d)`` member inputs into the heads' ``(h, N, d)`` and the lower's."""
    heads = noisy[:h] if noisy.shape[0] >= h else noisy.expand(h, -1, -1)
    lower = noisy[h] if noisy.shape[0] == h + 1 else noisy[0]
    return heads, lower


def closed_loop(trained, test, runs: int, seed: int) -> dict[str, dict[str, tuple[float, ...]]]:
    """Closed-loop UNCERTAINTY of one model per noise process and path (and the crash rate)."""
    from abnet.eval import evaluate
    from abnet.eval._metrics import control_uncertainty

    env = trained.task.make_env()
    cells: dict[str, dict[str, tuple[float, ...]]] = {}
    for label, noise in PROCESSES.items():
        row: dict[str, tuple[float, ...]] = {}
        for path in PATHS:
            wrapped = _OnePath(trained.policy, env, test.goal, trained.stats, path)
            res = evaluate(wrapped, env, test, trained.stats, runs=runs, noise=noise,
                           seed=seed, goal_tol=trained.task.goal_tol,
                           overtime=trained.task.overtime)
            m = res.metrics.to_dict()
            row[path] = (m["u1_uncertainty"], m["u2_uncertainty"], m["crash_rate"])
            obstacles = getattr(env, "obstacles", None)
            if path == "both" and obstacles is not None and len(obstacles) == 1:
                # robot2d: the share of runs that pass the obstacle on its lower side (y below
                # its centre where x reaches the centre): a side taken at random is spread
                # between runs that no step's control smoothing removes
                cx, cy = obstacles[0][0], obstacles[0][1]
                at = (res.states[..., 0] >= cx).to(torch.int64).argmax(dim=0)
                y = res.states[at, torch.arange(res.states.shape[1]), 1]
                row["below"] = (float((y < cy).to(torch.float64).mean()),)
            if path == "both":
                # the spread of u(x_t) over runs without the step's draw (states that drifted
                # apart) and the spread the step's draw adds at the run's own state
                horizon = res.labels.shape[0]
                clean = torch.stack(wrapped.clean_controls)[:horizon].to(res.controls.dtype)
                row["states"] = tuple(control_uncertainty(clean).tolist())
                row["draw"] = tuple(control_uncertainty(res.controls[:horizon] - clean).tolist())
        cells[label] = row
    return cells


def split(trained, test, draws: int, seed: int) -> dict[str, dict[str, tuple[float, ...]]]:
    """Cells of one model: ``{process: {path: (u1, u2, ...), 'corr': (...), ...}}``."""
    policy, stats = trained.policy, trained.stats
    env = trained.task.make_env()
    param = next(policy.parameters())
    states = test.states[:-1].to(env.dtype)
    goal = test.goal.to(env.dtype).expand(states.shape[0], -1)
    n_states = states.shape[0]
    obs = env.observation(states, goal).repeat(draws, 1)  # (draws * N, d), draw-major
    x = states.repeat(draws, 1).to(dtype=param.dtype)
    mean, std = stats.mean.to(env.dtype), stats.std.to(env.dtype)
    clean = ((obs - mean) / std).to(param.dtype)
    h = policy.heads
    copies = int(policy.input_copies)
    cells: dict[str, dict[str, tuple[float, ...]]] = {}
    for label, noise in PROCESSES.items():
        generator = torch.Generator().manual_seed(seed)
        noisy = noise.apply(obs, mean, std, copies, generator).to(param.dtype)
        heads_noisy, lower_noisy = _paths(noisy, h)
        clean_heads = clean.expand(h, -1, -1)
        inputs = {"both": (heads_noisy, lower_noisy), "heads": (heads_noisy, clean),
                  "lower": (clean_heads, lower_noisy)}
        row: dict[str, tuple[float, ...]] = {}
        with torch.no_grad():
            for path in PATHS:
                u, members = _controls(policy, x, *inputs[path])
                u = u.reshape(draws, n_states, -1)
                row[path] = tuple(u.std(dim=0).mean(dim=0).tolist())
                if path == "heads" and h > 1:
                    dev = members.reshape(h, draws, n_states, -1)
                    dev = dev - dev.mean(dim=1, keepdim=True)
                    var = dev.pow(2).mean(dim=1)  # (h, N, q)
                    cov = torch.einsum("adnq,bdnq->abnq", dev, dev) / draws
                    denom = (var.unsqueeze(0) * var.unsqueeze(1)).sqrt().clamp_min(1e-30)
                    corr = cov / denom
                    off = ~torch.eye(h, dtype=torch.bool).unsqueeze(-1).unsqueeze(-1)
                    off = off.expand_as(corr)
                    row["corr"] = tuple(
                        corr[off].reshape(-1, n_states, corr.shape[-1]).mean(dim=(0, 1)).tolist()
                    )
                    fused = u - u.mean(dim=0, keepdim=True)
                    ratio = fused.pow(2).mean(dim=0) / var.mean(dim=0).clamp_min(1e-30)
                    row["var ratio"] = tuple(ratio.mean(dim=0).tolist())
        cells[label] = row
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", default=list(DEFAULT),
                        help="pretrained:NAME or a checkpoint folder (default: the shipped "
                             "robot policies)")
    parser.add_argument("--test-data", type=Path, default=None,
                        help="test set for every model (default: each pretrained card's)")
    parser.add_argument("--goal", type=float, default=None,
                        help="test on the trajectory whose goal is nearest (default: the mean "
                             "goal, robot2d: head-on)")
    parser.add_argument("--draws", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--closed-loop", type=int, default=0, metavar="RUNS",
                        help="also measure the split in closed loop with RUNS runs")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"open-loop control std over {args.draws} noise draws per state, mean over the test "
          "trajectory's states; cells u1 / u2\n")
    for spec in args.models:
        trained = load_trained(Path(spec) if not spec.startswith("pretrained:") else spec)
        test = _test_set(spec, args.test_data, trained.task.name, args.goal)
        cells = split(trained, test, args.draws, args.seed)
        print(f"### {spec} ({trained.task.name}, {trained.policy.heads} heads, trajectory "
              f"{test.trajectory_id}, {test.states.shape[0] - 1} states)\n")
        extra = ["corr", "var ratio"] if trained.policy.heads > 1 else []
        print("| noise | " + " | ".join(PATHS + tuple(extra)) + " |")
        print("|---|" + "---|" * (len(PATHS) + len(extra)))
        for label, row in cells.items():
            vals = [" / ".join(f"{v:.4f}" for v in row[k]) for k in (*PATHS, *extra)]
            print(f"| {label} | " + " | ".join(vals) + " |")
        print()
        if args.closed_loop:
            loop = closed_loop(trained, test, args.closed_loop, args.seed)
            print(f"closed loop, {args.closed_loop} runs; cells u1 / u2 UNCERTAINTY / crash "
                  "rate\n")
            side = "below" in next(iter(loop.values()))
            print("| noise | " + " | ".join(PATHS) + " | both: states | both: draw |"
                  + (" below |" if side else ""))
            print("|---|" + "---|" * (len(PATHS) + 2 + side))
            for label, row in loop.items():
                vals = [f"{row[k][0]:.4f} / {row[k][1]:.4f} / {100 * row[k][2]:.0f}%"
                        for k in PATHS]
                vals += [" / ".join(f"{v:.4f}" for v in row[k]) for k in ("states", "draw")]
                if "below" in row:
                    vals.append(f"{100 * row['below'][0]:.0f}%")
                print(f"| {label} | " + " | ".join(vals) + " |")
            print()


if __name__ == "__main__":
    main()
