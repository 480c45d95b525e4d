"""Throughput of the batched driving-camera renderer, plus sample images.

    .venv/bin/python benchmarks/render.py [--threads 2] [--out benchmarks/results] [--gif]

Writes ``render_grid.png`` (random scenarios, and one approach where the parked car grows)
and, with ``--gif``, ``render_nmpc.gif`` (an NMPC episode; needs casadi).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from abnet.envs.driving import DrivingEnv, render_frames, save_gif


def fps(env: DrivingEnv, batch: int, repeats: int) -> float:
    x, sc = env.reset(batch, seed=0)
    x[:, 0] = torch.rand(batch, generator=torch.Generator().manual_seed(1)) * 30.0
    render_frames(x, sc.road, sc.obstacle, sc.appearance)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        render_frames(x, sc.road, sc.obstacle, sc.appearance)
        best = min(best, time.perf_counter() - t)
    return batch / best


def grid(env: DrivingEnv, path: Path) -> None:
    from PIL import Image

    x, _ = env.reset(12, seed=4)
    x[:, 0] = torch.linspace(0.0, 15.0, 12)
    random = env.render(x)
    xa, sc = env.reset(1, seed=2)
    xa = xa.repeat(6, 1)
    xa[:, 0] = float(sc.obstacle.s0[0]) - torch.tensor([40.0, 30.0, 22.0, 15.0, 10.0, 6.5])
    approach = env.render(xa)
    frames = torch.cat([random, approach])  # 18 frames, 3 columns
    img = (frames.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    h, w = img.shape[1:3]
    pad = 4
    canvas = Image.new("RGB", (3 * w + 4 * pad, 6 * h + 7 * pad), (255, 255, 255))
    for k in range(18):
        r, c = divmod(k, 3)
        canvas.paste(Image.fromarray(img[k]), (pad + c * (w + pad), pad + r * (h + pad)))
    canvas.resize((canvas.width * 2, canvas.height * 2), Image.Resampling.NEAREST).save(path)


def gif(env: DrivingEnv, path: Path, steps: int = 60) -> None:
    from abnet.experts._nmpc import NMPCExpert

    x, sc = env.reset(1, seed=11)
    expert = NMPCExpert(env.config)
    states, _, _ = env.rollout(x, lambda z, t: expert(z, sc)[0], steps)
    save_gif(env.render(states[:, 0]), path, fps=10, scale=3)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--gif", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    env = DrivingEnv()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, 3x45x155")
    print("| batch | frames/s |")
    print("|---:|---:|")
    for batch in (64, 256, 1024):
        print(f"| {batch} | {fps(env, batch, args.repeats):.0f} |")
    grid(env, args.out / "render_grid.png")
    print(f"wrote {args.out / 'render_grid.png'}")
    if args.gif:
        gif(env, args.out / "render_nmpc.gif")
        print(f"wrote {args.out / 'render_nmpc.gif'}")


if __name__ == "__main__":
    main()
