"""Can the driving CNN + LSTM read its labels off the images? Held-out R² per quantity.

Usage::

    .venv/bin/python benchmarks/driving_probe.py DATA_DIR [--epochs 8] [--separate]

``DATA_DIR`` is an episode folder of ``abnet.data.generate_driving_dataset`` (e.g. the
``data`` folder of ``abnet reproduce driving``). Every ``--holdout``-th episode (default: 1
in 6) is held out. Three networks of the driving models' layers (Appendix B.3 CNN with its
last feature map max-pooled to 64 features and batch norm after every convolution, as the
authors' code and the models' defaults, then LSTM(64) and FC ``[32, 32]``, no dropout)
predict, each from its own FC on one shared CNN + LSTM (or, with ``--separate``, each with
its own CNN and LSTM: three times the cost):

- ``targets / next``: the desired speed and steering angle ``(v*, δ*)`` labelled with the
  state after the frame's control (the ``labels="next"`` of the models);
- ``targets / current``: the same with the frame's own state (the authors' data module);
- ``direct``: the controls ``(a, ω)`` of the NMPC expert.

Training follows the driving training loop: windows of ``--seq-len`` (32) consecutive frames
drawn at random from the training episodes, ``--batch`` (16) windows per step, LSTM state
from zeros at each window start, Adam 1e-3, MSE of the labels standardised by their training
mean and std. The networks see images only (no state). After every epoch the held-out R²
(``1 - SSE / SST`` over the frames of the held-out episodes' non-overlapping windows) of each
quantity is printed; the last is the result, printed as a table.

Measured on a shared, loaded 2-core machine (2 threads), 200 episodes x 100 steps of seed 0
(199 kept, 166 train / 33 held out): an epoch (32 steps of 16 x 32 frames) takes 100 to 120 s
with one shared trunk (``--separate`` about three times that), the default 8 epochs 865 s
(14 min; estimated 5 to 8 on idle cores), the frame cache 20 s on its first fill. Held-out R²
after 8 epochs: δ* 0.91 (next labels) / 0.91 (current), ω 0.85, v* 0.09 / 0.05, a 0.00
(without batch norm, ``--no-batch-norm``, after 7 epochs: δ* 0.81 / 0.78, ω 0.62, v* 0.04,
a 0.00). The speed labels hardly vary (held-out std 0.07 m/s around 8 m/s) and the
acceleration is not visible in frames, so v* and a are not read off the images.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import Tensor, nn

from abnet.data import DrivingDataset
from abnet.models import FC_HIDDEN
from abnet.nn import LSTM_SIZE, GroupedCNN, StackedLSTM, StackedMLP

# (formulation, labels, quantity names) of the networks trained side by side
PROBES = (("targets", "next", ("v*", "δ*")), ("targets", "current", ("v*", "δ*")),
          ("direct", "-", ("a", "ω")))


class Probe(nn.Module):
    """CNN (max-pooled) -> LSTM -> FC, ``heads`` FCs of two outputs each.

    Args:
        heads: FC heads (one per probed pair of quantities).
        separate: each head its own CNN and LSTM (else one shared CNN + LSTM).
        batch_norm: batch norm after every convolution.
    """

    def __init__(self, heads: int, separate: bool, batch_norm: bool = True) -> None:
        super().__init__()
        self.heads = heads
        trunks = heads if separate else 1
        self.cnn = GroupedCNN(trunks, dropout=0.0, pool="max", batch_norm=batch_norm)
        self.lstm = StackedLSTM(trunks, self.cnn.out_features, LSTM_SIZE)
        self.fc = StackedMLP(LSTM_SIZE, FC_HIDDEN, 2, heads=heads)

    def forward(self, frames: Tensor) -> Tensor:
        """``(B, T, 3, H, W)`` frames -> ``(heads, B, T, 2)`` predictions."""
        b, t = frames.shape[:2]
        k = self.cnn.heads
        images = frames.reshape(1, b * t, *frames.shape[2:]).expand(k, -1, -1, -1, -1)
        feats = self.cnn(images).reshape(k, b, t, -1)
        out, _ = self.lstm(feats)
        z = out.reshape(k, b * t, -1)
        return self.fc(z[0] if k == 1 else z).reshape(self.heads, b, t, 2)


def windows(rows: Tensor, seq_len: int) -> Tensor:
    """Non-overlapping windows ``(E * K, seq_len)`` of the episodes' frame rows ``(E, T)``."""
    starts = range(0, rows.shape[1] - seq_len + 1, seq_len)
    return torch.cat([rows[:, s:s + seq_len] for s in starts])


def r_squared(pred: Tensor, label: Tensor) -> Tensor:
    """``1 - SSE / SST`` per column of ``(N, q)`` predictions and labels."""
    sse = (pred - label).square().sum(0)
    sst = (label - label.mean(0)).square().sum(0)
    return 1 - sse / sst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--seq-len", type=int, default=32)
    parser.add_argument("--batch", type=int, default=16, help="windows per step")
    parser.add_argument("--holdout", type=int, default=6,
                        help="hold out every HOLDOUT-th episode (default 6: 1/6)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--separate", action="store_true",
                        help="one CNN + LSTM per probed pair (default: one shared)")
    parser.add_argument("--no-batch-norm", action="store_true",
                        help="CNN without batch norm (the models' batch_norm=False)")
    args = parser.parse_args()
    for name in ("epochs", "seq_len", "batch", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.holdout < 2:
        parser.error("--holdout must be >= 2")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    data = DrivingDataset(args.data)
    lengths = torch.bincount(data.episode_of)
    steps = int(lengths.min())
    if steps < args.seq_len:
        parser.error(f"--seq-len {args.seq_len} is longer than the shortest episode ({steps})")
    rows = torch.stack([torch.nonzero(data.episode_of == e).squeeze(1)[:steps]
                        for e in range(len(lengths))])  # (E, T) frame indices
    held = torch.arange(len(rows)) % args.holdout == args.holdout - 1
    train_rows, test_rows = rows[~held], rows[held]
    if len(test_rows) == 0:
        parser.error(f"{len(rows)} episodes leave none held out with --holdout {args.holdout}")
    labels = torch.stack([data.targets("next"), data.targets("current"), data.controls])
    train_frames = train_rows.reshape(-1)
    mean = labels[:, train_frames].mean(1, keepdim=True)  # (3, 1, 2)
    std = labels[:, train_frames].std(1, keepdim=True)
    scaled = (labels - mean) / std
    test_win = windows(test_rows, args.seq_len)
    data.render(test_win[:1].reshape(-1))  # fill the frame cache once
    print(f"{len(data.episode_ids)} episodes ({len(data.dropped)} failed NMPC runs dropped), "
          f"{len(train_rows)} train / {len(test_rows)} held out, {steps} steps; windows of "
          f"{args.seq_len}, {args.batch} per step; frames ready in "
          f"{time.perf_counter() - start:.0f} s", flush=True)

    net = Probe(len(PROBES), args.separate, batch_norm=not args.no_batch_norm)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    per_epoch = max(1, train_frames.numel() // (args.batch * args.seq_len))
    generator = torch.Generator().manual_seed(args.seed)
    r2 = torch.full((len(PROBES), 2), float("nan"))
    for epoch in range(args.epochs):
        net.train()
        total = 0.0
        for _ in range(per_epoch):
            ep = torch.randint(0, len(train_rows), (args.batch,), generator=generator)
            first = torch.randint(0, steps - args.seq_len + 1, (args.batch,),
                                  generator=generator)
            idx = train_rows[ep[:, None], first[:, None] + torch.arange(args.seq_len)]
            frames = data.render(idx.reshape(-1)).reshape(*idx.shape, *data.frame_shape)
            loss = (net(frames) - scaled[:, idx]).square().mean(dim=(1, 2, 3)).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
        net.eval()
        preds = []
        with torch.no_grad():
            for first in range(0, len(test_win), 64):
                idx = test_win[first:first + 64]
                frames = data.render(idx.reshape(-1)).reshape(*idx.shape, *data.frame_shape)
                preds.append(net(frames).reshape(len(PROBES), -1, 2))
        pred = torch.cat(preds, 1) * std + mean
        truth = labels[:, test_win.reshape(-1)]
        r2 = torch.stack([r_squared(p, y) for p, y in zip(pred, truth, strict=True)])
        cells = "  ".join(f"{form}/{lab} {names[0]} {r[0]:+.3f} {names[1]} {r[1]:+.3f}"
                          for (form, lab, names), r in zip(PROBES, r2, strict=True))
        print(f"epoch {epoch + 1}: train loss {total / per_epoch:.4f} ({per_epoch} steps)  "
              f"held-out R² {cells}  ({time.perf_counter() - start:.0f} s)", flush=True)
    print()
    spread = truth.std(1)  # (3, 2) held-out label std: what R² is relative to
    print("| formulation | labels | quantity | held-out label std | held-out R² |")
    print("|---|---|---|---|---|")
    for (form, lab, names), r, sd in zip(PROBES, r2, spread, strict=True):
        for name, value, sdv in zip(names, r.tolist(), sd.tolist(), strict=True):
            print(f"| {form} | {lab} | {name} | {sdv:.4f} | {value:.3f} |")
    print(f"\n{args.epochs} epochs of {per_epoch} steps, "
          f"{'separate' if args.separate else 'shared'} CNN + LSTM, "
          f"{time.perf_counter() - start:.0f} s, {args.threads} threads")


if __name__ == "__main__":
    main()
