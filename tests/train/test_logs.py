import csv
import math
import sys

import pytest
import torch

from abnet.cli import build_parser, main
from abnet.models import build_policy
from abnet.train import Split, TrainConfig, fit, load_checkpoint, read_metrics
from abnet.train._logs import COLUMNS, metrics_rows, write_metrics

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _policy(hocbf, seed=0):
    torch.manual_seed(seed)
    return build_policy("abnet", hocbf, 2, hidden=(8, 8), heads=2)


def _cfg(epochs):
    return TrainConfig(epochs=epochs, batch_size=16, progress=False)


def _expected_rows(history):
    """The rows metrics.csv must hold, computed here from the history alone."""
    rows, total = [], 0.0
    for h in history:
        total += h["seconds"]
        rows.append({"epoch": h["epoch"], "train_loss": h["train_loss"],
                     "val_loss": h["val_loss"], "seconds": h["seconds"],
                     "cumulative_seconds": total, "lr": h.get("lr")})
    return rows


def _assert_png(path):
    from PIL import Image

    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size[0] > 100 and image.size[1] > 100


def test_metrics_csv_rows_equal_the_returned_history(tmp_path, toy_hocbf, toy_split):
    res = fit(_policy(toy_hocbf), toy_split, config=_cfg(2), out=tmp_path)
    assert res.logs == tmp_path and len(res.history) == 2
    with open(tmp_path / "metrics.csv", newline="") as handle:
        raw = list(csv.reader(handle))
    assert tuple(raw[0]) == COLUMNS and len(raw) == 3
    # every value parsed back is the history's float, bit for bit
    assert read_metrics(tmp_path / "metrics.csv") == _expected_rows(res.history)
    assert read_metrics(tmp_path) == read_metrics(tmp_path / "metrics.csv")
    assert [float(r[5]) for r in raw[1:]] == [1e-3, 1e-3]  # the optimiser's learning rate
    assert res.history == load_checkpoint(tmp_path)["history"]
    _assert_png(tmp_path / "loss.png")
    assert not (tmp_path / "tensorboard").exists()


def test_resumed_run_continues_the_same_file(tmp_path, toy_hocbf, toy_split):
    ref = fit(_policy(toy_hocbf), toy_split, config=_cfg(2), out=tmp_path / "full")
    out = tmp_path / "part"

    def kill(record):
        raise KeyboardInterrupt  # the run dies after its first epoch

    with pytest.raises(KeyboardInterrupt):
        fit(_policy(toy_hocbf), toy_split, config=_cfg(2), out=out, on_epoch=kill)
    first = read_metrics(out)
    assert first == _expected_rows(load_checkpoint(out)["history"]) and len(first) == 1
    # a file out of step with the checkpoint (e.g. a row written by a later, lost session)
    # is rebuilt from the checkpoint's history
    (out / "metrics.csv").write_text((out / "metrics.csv").read_text() + "2,9,9,9,9,9\n")
    res = fit(_policy(toy_hocbf, seed=7), toy_split, config=_cfg(2), out=out, resume=True)
    assert res.resumed_from == 1
    rows = read_metrics(out)
    assert rows == _expected_rows(res.history) and rows[0] == first[0]
    assert [r["train_loss"] for r in rows] == [h["train_loss"] for h in ref.history]
    assert rows[1]["cumulative_seconds"] == first[0]["seconds"] + rows[1]["seconds"]
    _assert_png(out / "loss.png")
    # a finished run resumed again rewrites the same rows
    (out / "loss.png").unlink()
    fit(_policy(toy_hocbf), toy_split, config=_cfg(2), out=out, resume=True)
    assert read_metrics(out) == rows and (out / "loss.png").is_file()


def test_logs_go_to_a_given_folder_or_nowhere(tmp_path, toy_hocbf, toy_split):
    res = fit(_policy(toy_hocbf), toy_split, config=_cfg(1), logs=tmp_path / "logs")
    assert res.checkpoint is None and res.logs == tmp_path / "logs"
    assert read_metrics(tmp_path / "logs") == _expected_rows(res.history)
    res = fit(_policy(toy_hocbf), toy_split, config=_cfg(1), out=tmp_path / "run", logs=False)
    assert res.logs is None and sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "checkpoint.pt"]
    assert fit(_policy(toy_hocbf), toy_split, config=_cfg(1)).logs is None
    # a fresh run replacing another removes that run's logs (they would describe the other)
    old = tmp_path / "old"
    fit(_policy(toy_hocbf), toy_split, config=_cfg(1), out=old)
    assert (old / "metrics.csv").is_file() and (old / "loss.png").is_file()

    class Dies(Split):
        def batches(self, batch_size, generator):
            raise KeyboardInterrupt  # killed in its first epoch

    with pytest.raises(KeyboardInterrupt):
        fit(_policy(toy_hocbf), Dies(toy_split.x, toy_split.z, toy_split.u), config=_cfg(2),
            out=old, overwrite=True)
    assert not (old / "metrics.csv").exists() and not (old / "loss.png").exists()
    with pytest.raises(TypeError, match="logs must be a bool or a folder"):
        fit(_policy(toy_hocbf), toy_split, config=_cfg(1), logs=3)


def test_rows_of_records_without_lr_or_with_further_quantities(tmp_path):
    history = [{"epoch": 1, "train_loss": 0.5, "val_loss": None, "seconds": 1.25},
               {"epoch": 2, "train_loss": 0.25, "val_loss": None, "seconds": 0.5,
                "lr": 1e-4, "grad_norm": 3.0}]
    write_metrics(tmp_path, history)
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert header == ",".join(COLUMNS) + ",grad_norm"
    rows = read_metrics(tmp_path)
    assert rows == metrics_rows(history)
    assert rows[0]["val_loss"] is None and rows[0]["lr"] is None and rows[0]["grad_norm"] is None
    assert rows[1]["cumulative_seconds"] == 1.75 and rows[1]["grad_norm"] == 3.0
    write_metrics(tmp_path, [])
    assert (tmp_path / "metrics.csv").read_text() == ",".join(COLUMNS) + "\n"


def test_driving_training_writes_the_same_files(tmp_path, driving_episodes):
    from abnet.train import train_driving

    res = train_driving("bnet", out=tmp_path / "run", data=driving_episodes, epochs=1,
                        batch_size=2, seq_len=4, val_fraction=0.5, progress=False)
    rows = read_metrics(tmp_path / "run")
    assert rows == _expected_rows(res.history) and len(rows) == 1
    assert rows[0]["val_loss"] is not None and rows[0]["lr"] == 1e-3
    _assert_png(tmp_path / "run" / "loss.png")


def test_train_api_and_cli_write_the_logs(tmp_path, capsys):
    from abnet.train import train

    trained = train("robot2d", "bnet", epochs=2, generate_trajectories=2, out=tmp_path / "a",
                    progress=False)
    assert read_metrics(tmp_path / "a") == _expected_rows(trained.result.history)
    _assert_png(tmp_path / "a" / "loss.png")
    assert main(["train", "robot2d", "--model", "bnet", "--epochs", "1", "--trajectories", "2",
                 "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert read_metrics(tmp_path / "b") == _expected_rows(load_checkpoint(tmp_path / "b")[
        "history"])
    _assert_png(tmp_path / "b" / "loss.png")


def _subparser(name):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices[name]


@pytest.mark.parametrize("command", ["train", "reproduce"])
def test_tensorboard_option_has_help(command):
    action = next(a for a in _subparser(command)._actions if "--tensorboard" in a.option_strings)
    assert "TensorBoard" in action.help and "abnet[logs]" in action.help
    assert "--tensorboard" in _subparser(command).format_help()


def _hide_tensorboard(monkeypatch):
    for name in ("tensorboard", "torch.utils.tensorboard"):
        monkeypatch.setitem(sys.modules, name, None)  # import fails as if not installed


def test_tensorboard_missing_is_a_one_line_error(tmp_path, capsys, monkeypatch, toy_hocbf,
                                                 toy_split):
    _hide_tensorboard(monkeypatch)
    out = tmp_path / "run"
    assert main(["train", "robot2d", "--model", "bnet", "--epochs", "1", "--trajectories", "2",
                 "--out", str(out), "--no-progress", "--tensorboard"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert "tensorboard" in err and "pip install 'abnet[logs]'" in err
    assert not out.exists()  # refused before any work
    assert main(["reproduce", "robot2d", "--quick", "--out", str(tmp_path / "rep"),
                 "--tensorboard"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "abnet[logs]" in err and not (tmp_path / "rep").exists()
    with pytest.raises(ImportError, match=r"abnet\[logs\]"):
        fit(_policy(toy_hocbf), toy_split, config=_cfg(1), out=tmp_path / "f", tensorboard=True)
    assert not (tmp_path / "f" / "metrics.csv").exists()


def _scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)]
            for tag in acc.Tags()["scalars"]}


def test_tensorboard_events_read_back_equal_the_history(tmp_path, toy_hocbf, toy_split):
    pytest.importorskip("tensorboard")
    out = tmp_path / "run"

    def kill(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(_policy(toy_hocbf), toy_split, config=_cfg(2), out=out, on_epoch=kill,
            tensorboard=True)
    first = _scalars(out / "tensorboard")
    assert [s for s, _ in first["loss/train"]] == [1]
    res = fit(_policy(toy_hocbf), toy_split, config=_cfg(2), out=out, resume=True,
              tensorboard=True)
    scalars = _scalars(out / "tensorboard")
    assert set(scalars) == {"loss/train", "loss/val", "time/epoch_seconds",
                            "time/cumulative_seconds", "lr"}
    rows = read_metrics(out)
    for tag, key in (("loss/train", "train_loss"), ("loss/val", "val_loss"),
                     ("time/epoch_seconds", "seconds"),
                     ("time/cumulative_seconds", "cumulative_seconds"), ("lr", "lr")):
        # each epoch once (the first session's events replaced), stored as float32
        assert [s for s, _ in scalars[tag]] == [1, 2], tag
        for (_, value), row in zip(scalars[tag], rows, strict=True):
            assert math.isclose(value, row[key], rel_tol=1e-6), (tag, value, row[key])
    assert [r["train_loss"] for r in rows] == [h["train_loss"] for h in res.history]


def test_cli_tensorboard_writes_events(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    out = tmp_path / "run"
    assert main(["train", "robot2d", "--model", "bnet", "--epochs", "2", "--trajectories", "2",
                 "--out", str(out), "--no-progress", "--tensorboard"]) == 0
    scalars = _scalars(out / "tensorboard")
    rows = read_metrics(out)
    assert [s for s, _ in scalars["loss/val"]] == [1, 2]
    assert [v for _, v in scalars["loss/val"]] == pytest.approx(
        [r["val_loss"] for r in rows], rel=1e-6)


def test_reproduce_passes_tensorboard_to_every_model(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    from abnet.envs import Robot2D
    from abnet.experts import generate_dataset
    from abnet.reproduce import reproduce

    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=2, steps=60, seed=0).save(data)
    out = tmp_path / "repro"
    reproduce("robot2d", quick=True, data=data, out=out, epochs=1, runs=1, models=["BNet"],
              tensorboard=True)
    folder = out / "models" / "bnet"
    rows = read_metrics(folder)
    assert [s for s, _ in _scalars(folder / "tensorboard")["loss/train"]] == [1]
    assert _scalars(folder / "tensorboard")["loss/train"][0][1] == pytest.approx(
        rows[0]["train_loss"], rel=1e-6)


def test_a_signal_right_after_the_checkpoint_still_logs_its_epoch(tmp_path, toy_hocbf,
                                                                     toy_split, monkeypatch):
    import os
    import signal

    import abnet.train._loop as loop

    saved = loop.save_checkpoint

    def save_then_signalled(state, target):
        saved(state, target)
        os.kill(os.getpid(), signal.SIGTERM)  # arrives before metrics.csv is written

    def terminated(signum, frame):
        raise SystemExit(143)

    previous = signal.signal(signal.SIGTERM, terminated)
    try:
        monkeypatch.setattr(loop, "save_checkpoint", save_then_signalled)
        with pytest.raises(SystemExit):
            fit(_policy(toy_hocbf), toy_split, config=_cfg(3), out=tmp_path)
    finally:
        signal.signal(signal.SIGTERM, previous)
    history = load_checkpoint(tmp_path)["history"]
    assert len(history) == 1  # the signal ended the run after its first epoch's checkpoint
    assert read_metrics(tmp_path) == _expected_rows(history)
