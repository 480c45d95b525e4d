"""Training logs in the run folder: ``metrics.csv``, ``loss.png`` and TensorBoard events.

Every file is made from the run's history (one record per epoch, the list stored in the
checkpoint), so it always equals it: ``metrics.csv`` is rewritten atomically after every
epoch (a killed run leaves a complete file; a resumed run rebuilds it from the checkpoint's
history and goes on), ``loss.png`` is redrawn at the end of training and after an epoch when
drawing costs little against the epoch (:data:`PLOT_SHARE`), and the TensorBoard events
(``tensorboard/``, optional: ``pip install 'abnet[logs]'``) of a resumed run replace those of
the earlier sessions from the first epoch on (TensorBoard's ``purge_step``).

The TensorBoard writer opens its event file by name (and again at every flush), so the
``tensorboard`` folder must be one no other user can put a link into: it is created if
missing and refused when it is a symbolic link, not a folder, another user's, or writable by
every user without the sticky bit (:func:`event_folder`); each session's event file name ends
in 16 random hexadecimal digits, so no link can be planted under it in advance.

Columns of ``metrics.csv``: ``epoch``, ``train_loss``, ``val_loss`` (empty without validation
data), ``seconds`` (the epoch's wall time: training and validation), ``cumulative_seconds``
(sum of ``seconds`` up to the epoch, over every session of the run), ``lr`` (the optimiser's
learning rate in the epoch; empty in records of runs made before it was recorded), then any
further quantity the records hold, in order of appearance.
"""

from __future__ import annotations

import csv
import io
import math
import os
import secrets
import stat
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from ..checkpoint import atomic_write, atomic_write_text, check_output_folder

__all__ = [
    "COLUMNS",
    "LOSS_PLOT_NAME",
    "METRICS_NAME",
    "PLOT_GUESS",
    "PLOT_SHARE",
    "TENSORBOARD_DIR",
    "RunLog",
    "event_folder",
    "metrics_rows",
    "plot_loss",
    "read_metrics",
    "require_tensorboard",
    "write_metrics",
]

METRICS_NAME = "metrics.csv"
LOSS_PLOT_NAME = "loss.png"
TENSORBOARD_DIR = "tensorboard"
COLUMNS = ("epoch", "train_loss", "val_loss", "seconds", "cumulative_seconds", "lr")
# Redraw loss.png after an epoch only when its last drawing (before the first: PLOT_GUESS
# seconds) took at most this share of the epoch's wall time; it is always drawn at the end.
# Measured on a loaded 2-core machine: a drawing takes 0.2-0.5 s (3 to 200 epochs),
# matplotlib's first import 1.5-3 s more (not counted), writing metrics.csv about 10 ms.
PLOT_SHARE = 0.02
PLOT_GUESS = 0.5
_TAGS = {"train_loss": "loss/train", "val_loss": "loss/val", "seconds": "time/epoch_seconds",
         "cumulative_seconds": "time/cumulative_seconds", "lr": "lr"}
_EXTRA = "pip install 'abnet[logs]'"


def require_tensorboard() -> Any:
    """``torch.utils.tensorboard.SummaryWriter``, or an ``ImportError`` naming the extra.

    Raises:
        ImportError: when the ``tensorboard`` package is not installed.
    """
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ImportError(f"tensorboard=True (--tensorboard) needs the tensorboard package: "
                          f"{_EXTRA} (or pip install tensorboard)") from err
    return SummaryWriter


def event_folder(folder: str | os.PathLike[str]) -> Path:
    """``folder/tensorboard``, created if missing: a folder of this user no one else can fill.

    Raises:
        ValueError: when it is a symbolic link, not a folder, belongs to another user, or may
            be written by every user without the sticky bit (another user could then plant a
            link where the writer opens its event file), or when ``folder`` itself could be
            redirected (:func:`abnet.checkpoint.check_output_folder`).
    """
    folder = Path(folder)
    check_output_folder(folder, f"the run folder {folder}")
    events = folder / TENSORBOARD_DIR
    folder.mkdir(parents=True, exist_ok=True)
    try:
        os.mkdir(events)  # (fails on anything already there, a link included)
    except FileExistsError:
        pass
    info = os.lstat(events)
    why = None
    if stat.S_ISLNK(info.st_mode):
        why = "is a symbolic link"
    elif not stat.S_ISDIR(info.st_mode):
        why = "is not a folder"
    elif hasattr(os, "geteuid") and info.st_uid != os.geteuid():
        why = f"belongs to another user (uid {info.st_uid})"
    elif info.st_mode & stat.S_IWOTH and not info.st_mode & stat.S_ISVTX:
        why = (f"may be written by every user (mode {stat.S_IMODE(info.st_mode):04o}, no "
               "sticky bit)")
    if why is not None:
        raise ValueError(f"the TensorBoard folder {events} {why}: abnet does not write event "
                         "files there; remove it, or write to a folder only you can write")
    return events


def metrics_rows(history: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of ``metrics.csv``: each record with its ``cumulative_seconds``.

    Args:
        history: one dict per epoch (``epoch``, ``train_loss``, ``val_loss``, ``seconds``
            and optionally ``lr`` and further quantities), in epoch order.

    Returns:
        One dict per epoch with the keys :data:`COLUMNS` (``None`` where a record has no
        value) followed by the records' further keys.
    """
    extras = list(dict.fromkeys(k for record in history for k in record if k not in COLUMNS))
    rows, total = [], 0.0
    for record in history:
        total += float(record.get("seconds") or 0.0)
        row = {k: record.get(k) for k in COLUMNS}
        row["cumulative_seconds"] = total
        rows.append(row | {k: record.get(k) for k in extras})
    return rows


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back to the same float
    return str(value)


def _value(text: str) -> Any:
    if text == "":
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def write_metrics(folder: str | os.PathLike[str], history: Sequence[dict[str, Any]]) -> Path:
    """Write ``folder/metrics.csv`` of ``history`` atomically (see :func:`metrics_rows`).

    Returns:
        The path of the file.
    """
    rows = metrics_rows(history)
    columns = list(rows[0]) if rows else list(COLUMNS)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row[k]) for k in columns])
    return atomic_write_text(Path(folder) / METRICS_NAME, buffer.getvalue())


def read_metrics(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read a ``metrics.csv`` back: one dict per row, numbers parsed, empty cells ``None``.

    Args:
        path: the file, or the run folder that holds it.

    Returns:
        The rows, as :func:`metrics_rows` made them (floats equal to the history's).
    """
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_NAME
    with open(path, newline="") as handle:
        return [{k: _value(v) for k, v in row.items()} for row in csv.DictReader(handle)]


def plot_loss(folder: str | os.PathLike[str], history: Sequence[dict[str, Any]],
              title: str | None = None) -> Path:
    """Draw ``folder/loss.png``: training and validation loss against the epoch.

    The y axis is logarithmic when every plotted loss is positive. Drawn with matplotlib's
    Agg canvas (no pyplot, no display), written atomically.

    Args:
        folder: where ``loss.png`` goes.
        history: one dict per epoch (``epoch``, ``train_loss``, ``val_loss``).
        title: the plot's title.

    Returns:
        The path of the file.
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, MaxNLocator, NullFormatter

    epochs = [int(r["epoch"]) for r in history]
    series = {"train": [r.get("train_loss") for r in history],
              "validation": [r.get("val_loss") for r in history]}
    # fixed margins: a layout engine would double the drawing time
    fig = Figure(figsize=(6.0, 4.0), dpi=100)
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.12, top=0.92)
    ax = fig.add_subplot()
    shown: list[float] = []
    for label, values in series.items():
        points = [(e, float(v)) for e, v in zip(epochs, values, strict=True)
                  if v is not None and math.isfinite(float(v))]
        if points:
            ax.plot(*zip(*points, strict=True), marker="o" if len(points) < 30 else None,
                    markersize=3, label=label)
            shown += [v for _, v in points]
    if shown and min(shown) > 0:
        ax.set_yscale("log")
        plain = FuncFormatter(lambda v, _: f"{v:.3g}")  # (mathtext labels draw slowly)
        ax.yaxis.set_major_formatter(plain)
        # minor ticks labelled only when the curve spans less than a decade (few major ticks)
        ax.yaxis.set_minor_formatter(plain if max(shown) < 10 * min(shown) else NullFormatter())
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    if title:
        ax.set_title(title)
    if shown:
        ax.legend()
    ax.grid(True, alpha=0.3)

    def write(handle: IO[bytes]) -> None:
        fig.savefig(handle, format="png")

    return atomic_write(Path(folder) / LOSS_PLOT_NAME, write)


class RunLog:
    """The log files of one :func:`abnet.train.fit` call, all made from its history.

    Args:
        folder: where the files go (created); ``None``: nothing is written.
        tensorboard: also write TensorBoard events into ``folder/tensorboard``.
        title: title of the loss plot (the model's name).
    """

    def __init__(self, folder: str | os.PathLike[str] | None, *, tensorboard: bool = False,
                 title: str | None = None) -> None:
        self.folder = None if folder is None else Path(folder)
        self.title = title
        self.plot_seconds: float | None = None  # how long the last drawing took
        self.writer: Any = None
        self._summary_writer = require_tensorboard() if tensorboard else None

    def start(self, history: Sequence[dict[str, Any]]) -> None:
        """Write the files of the run so far (a resumed run's checkpoint history).

        A fresh run (empty ``history``) writes nothing yet and removes the ``metrics.csv`` and
        ``loss.png`` of a run it replaces.
        """
        if self.folder is None:
            return
        if history:
            write_metrics(self.folder, history)
        else:
            for name in (METRICS_NAME, LOSS_PLOT_NAME):
                (self.folder / name).unlink(missing_ok=True)
        if self._summary_writer is not None:
            # purge_step=1: events an earlier session wrote are hidden, and the history is
            # logged again, so the events equal the history whatever the earlier ones were
            # an unpredictable file name: no link can wait for it in the folder
            self.writer = self._summary_writer(str(event_folder(self.folder)), purge_step=1,
                                               filename_suffix="." + secrets.token_hex(8))
            for row in metrics_rows(history):
                self._scalars(row)
            self.writer.flush()

    def epoch(self, history: Sequence[dict[str, Any]]) -> None:
        """After an epoch (its record last in ``history``): update the files."""
        if self.folder is None:
            return
        write_metrics(self.folder, history)
        if self.writer is not None:
            self._scalars(metrics_rows(history)[-1])
            self.writer.flush()
        spent = float(history[-1].get("seconds") or 0.0)
        guess = PLOT_GUESS if self.plot_seconds is None else self.plot_seconds
        if guess <= PLOT_SHARE * spent:
            self._plot(history)

    def finish(self, history: Sequence[dict[str, Any]]) -> None:
        """At the end of training: the final plot; the event file is closed."""
        if self.folder is None:
            return
        if history:
            self._plot(history)
        self.close()

    def close(self) -> None:
        """Close the TensorBoard writer (if any)."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def _plot(self, history: Sequence[dict[str, Any]]) -> None:
        assert self.folder is not None
        import matplotlib.figure  # noqa: F401  (imported once, not timed as drawing)

        t0 = time.perf_counter()
        plot_loss(self.folder, history, self.title)
        self.plot_seconds = time.perf_counter() - t0

    def _scalars(self, row: dict[str, Any]) -> None:
        step = int(row["epoch"])
        for key, value in row.items():
            if key == "epoch" or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            self.writer.add_scalar(_TAGS.get(key, key), float(value), step)
