"""Do a driving model's targets follow the image, and are its penalties saturated?

Usage::

    .venv/bin/python benchmarks/driving_targets.py CHECKPOINT [CHECKPOINT ...] --data DATA_DIR

``CHECKPOINT`` is a driving model folder (e.g. ``DIR/models/bnet`` of ``abnet reproduce
driving``) trained on the episodes in ``DATA_DIR`` (``DIR/data``). On the checkpoint's held-out
validation episodes (each one sequence from a zero LSTM state, eval mode, the expert's frames
and states) it prints:

- the held-out R² of v* and δ* (the targets of
  :func:`abnet.train._driving.held_out_targets`, fused as the models fuse them);
- the spread (std over frames) of the predicted targets against the labels' spread: a
  constant target has R² ≈ 0 and a spread near 0;
- for the BarrierNet models, the share of frames whose top-order penalty of each HOCBF row
  (obstacle, left and right lane edge) lies above 95% of ``penalty_scale``: a saturated
  penalty map (README, "Why the BarrierNets did not read the image").
"""

from __future__ import annotations

import argparse

import torch

from abnet.data import DrivingDataset
from abnet.train._driving import held_out_targets, load_driving_model, r2_score


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--data", required=True, help="the models' episode folder")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dataset = DrivingDataset(args.data)
    for path in args.checkpoints:
        model, payload = load_driving_model(path)
        episodes = payload["val_episodes"]
        pred, true, top = held_out_targets(model, dataset, episodes)
        r2 = r2_score(pred, true).tolist()
        print(f"{path}: {model.kind}, {len(true)} held-out frames of {len(episodes)} episodes")
        print(f"  R²  v* {r2[0]:.3f}  δ* {r2[1]:.3f}")
        print(f"  spread of the targets (v*, δ*) {pred.std(0).tolist()}, of the labels "
              f"{true.std(0).tolist()}")
        if top is not None:
            share = (top > 0.95 * model.barrier.penalty_scale).double().mean((0, 1))
            print(f"  share of frames with p_2 > 0.95 x {model.barrier.penalty_scale:g} per "
                  f"row (obstacle, lane left, lane right): "
                  + ", ".join(f"{v:.2f}" for v in share.tolist()))

if __name__ == "__main__":
    main()
