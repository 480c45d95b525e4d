"""Bad input to the ``abnet`` command: every case is one ``error:`` line on stderr, exit 2.

Each case names what it feeds the CLI and a fragment the message must hold (the file or
option at fault). Nothing here trains for more than one epoch on a few samples.
"""

import errno
import pathlib
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from abnet.cli import main


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """Three short robot2d expert trajectories saved as .npz."""
    from abnet.envs import Robot2D
    from abnet.experts import generate_dataset

    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=20, seed=0).save(path)
    return path


def _one_line_error(capsys, argv, *fragments):
    """Run the CLI; check exit status 2 and a single ``error:`` line holding ``fragments``."""
    status = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert status == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    for fragment in fragments:
        assert str(fragment) in lines[0], (fragment, lines[0])
    return lines[0]


def _parse_error(capsys, argv, fragment):
    """Parse ``argv``; check the parser's exit status 2 and one ``error:`` line holding
    ``fragment``."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    assert fragment in err


def _train(out, *extra):
    return ["train", "robot2d", "--model", "e2e", "--epochs", "1", "--out", out,
            "--no-progress", *extra]


def _eval(checkpoint, *extra):
    return ["eval", "robot2d", "--checkpoint", checkpoint, "--runs", "1", "--steps", "2",
            *extra]


# ------------------------------------------------------------------- unreadable data files

def _half_npz(path, tiny_data):
    path.write_bytes(tiny_data.read_bytes()[:300])


DATA_FILES = {
    "empty .mat (MatReadError)": ("d.mat", lambda p, _: p.write_bytes(b"")),
    "text named .mat": ("d.mat", lambda p, _: p.write_text("x,y\n1,2\n" * 40)),
    "text named .npz": ("d.npz", lambda p, _: p.write_text("hello\n")),
    "truncated .npz (BadZipFile)": ("d.npz", _half_npz),
    "empty .npz (EOFError)": ("d.npz", lambda p, _: p.write_bytes(b"")),
    "pickle named .npz": ("d.npz", lambda p, _: p.write_bytes(pickle.dumps({"a": 1}))),
}


@pytest.mark.parametrize("case", list(DATA_FILES))
def test_unreadable_data_file(tmp_path, capsys, tiny_data, case):
    name, write = DATA_FILES[case]
    path = tmp_path / name
    write(path, tiny_data)
    _one_line_error(capsys, _train(tmp_path / "out", "--data", path), path)


def _bad_values(path, tiny_data, name, row, col, value):
    import numpy as np

    with np.load(tiny_data) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[name] = arrays[name].astype(np.result_type(arrays[name], np.asarray(value)))
    arrays[name][row, col] = value
    np.savez(path, **arrays)


def _one_row_mat(path, _):
    from scipy.io import savemat

    savemat(path, {"data": [[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]]})


def _huge_mat(path, _):
    import numpy as np
    from scipy.io import savemat

    data = np.zeros((10, 7))
    data[:, 0] = np.arange(10.0)
    data[6, 5] = 1e300
    savemat(path, {"data": data})


BAD_VALUES = {  # name: (file, writer, fragments of the message)
    "NaN in an .npz input": ("bad.npz", lambda p, t: _bad_values(p, t, "inputs", 5, 1, np.nan),
                             ["inputs column 1 ('py')", "non-finite", "row 5"]),
    "complex .npz label": ("bad.npz", lambda p, t: _bad_values(p, t, "labels", 2, 0, 1 + 1j),
                           ["labels holds complex values", "column 0 ('u1')", "row 2"]),
    "1e300 in a .mat column": ("bad.mat", _huge_mat, ["column 5 ('u1')", "|x| > 1e+06",
                                                      "row 6"]),
    "one-row .mat": ("bad.mat", _one_row_mat, ["holds 1 row(s)"]),
}


@pytest.mark.parametrize("case", list(BAD_VALUES))
def test_bad_values_in_the_data_file(tmp_path, capsys, tiny_data, case):
    name, write, fragments = BAD_VALUES[case]
    path = tmp_path / name
    write(path, tiny_data)
    _one_line_error(capsys, _train(tmp_path / "out", "--data", path), path, *fragments)
    assert not (tmp_path / "out" / "checkpoint.pt").exists()


def test_unreadable_test_data(tmp_path, capsys):
    path = tmp_path / "test.mat"
    path.write_bytes(b"")
    run = tmp_path / "run"
    assert main([str(a) for a in _train(run, "--trajectories", "2")]) == 0
    capsys.readouterr()
    _one_line_error(capsys, _eval(run, "--test-data", path), path)


def test_missing_folder_and_unknown_data_files(tmp_path, capsys):
    _one_line_error(capsys, _train(tmp_path / "o", "--data", tmp_path / "nope.npz"),
                    "no data file", "nope.npz")
    (tmp_path / "dir.npz").mkdir()
    _one_line_error(capsys, _train(tmp_path / "o", "--data", tmp_path / "dir.npz"),
                    "dir.npz is a folder")
    (tmp_path / "d.csv").write_text("1,2\n")
    _one_line_error(capsys, _train(tmp_path / "o", "--data", tmp_path / "d.csv"),
                    "must be a .mat or .npz file")


# ------------------------------------------------------------------ unreadable checkpoints

CHECKPOINTS = {
    "empty (EOFError)": lambda p: p.write_bytes(b""),
    "random bytes": lambda p: p.write_bytes(bytes(range(7, 256)) * 9),
    "plain pickle (UnpicklingError)": lambda p: p.write_bytes(pickle.dumps({"epoch": 1})),
    "truncated": lambda p: p.write_bytes(_saved_bytes()[:500]),
    "a tensor, not a dict": lambda p: torch.save(torch.zeros(2), p),
}


def _saved_bytes():
    import io

    buffer = io.BytesIO()
    torch.save({"w": torch.zeros(500)}, buffer)
    return buffer.getvalue()


@pytest.mark.parametrize("case", list(CHECKPOINTS))
def test_unreadable_checkpoint(tmp_path, capsys, case):
    path = tmp_path / "checkpoint.pt"
    CHECKPOINTS[case](path)
    _one_line_error(capsys, _eval(path), "cannot load the checkpoint", path)
    _one_line_error(capsys, ["eval", "driving", "--checkpoint", path, "--runs", "1"], path)
    _one_line_error(capsys, _train(tmp_path, "--resume"), path)


def test_missing_checkpoint_and_wrong_kind(tmp_path, capsys):
    _one_line_error(capsys, _eval(tmp_path / "none"), "no checkpoint at")
    path = tmp_path / "other.pt"
    torch.save({"format": "something else"}, path)
    _one_line_error(capsys, _eval(path), "not a robot-task model")


def test_random_checkpoint_through_the_real_entry_point(tmp_path):
    path = tmp_path / "c.pt"
    path.write_bytes(pickle.dumps({"epoch": 1}, protocol=4))  # torch warns on this one
    proc = subprocess.run([sys.executable, "-m", "abnet", "eval", "robot2d", "--checkpoint",
                           str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert str(path) in proc.stderr


# ----------------------------------------------------------------- options and arguments

@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["train", "robot2d", "--model", "mlp", "--out", "x"], "argument --model: invalid"),
        (["train", "robot2d", "--model", "e2e", "--epochs", "-3", "--out", "x"],
         "expected a positive integer, got -3"),
        (["train", "robot2d", "--model", "e2e", "--epochs", "ten", "--out", "x"],
         "expected a positive integer, got 'ten'"),
        (["train", "robot2d", "--model", "e2e"], "--out"),
        (["eval", "robot2d", "--checkpoint", "x", "--noise-mode", "pink"], "--noise-mode"),
        (["fly"], "invalid choice: 'fly'"),
    ],
    ids=["bad-model", "negative-epochs", "epochs-not-int", "missing-out", "bad-choice",
         "unknown-command"],
)
def test_bad_options(capsys, argv, fragment):
    _parse_error(capsys, argv, fragment)


def test_resume_with_overwrite(tmp_path, capsys):
    _one_line_error(capsys, _train(tmp_path, "--resume", "--overwrite"), "exclude each other")


# ------------------------------------------------- outputs: checked before any work is done

def test_out_that_is_a_file(tmp_path, capsys, tiny_data, monkeypatch):
    out = tmp_path / "out.txt"
    out.write_text("mine")
    _forbid_training(monkeypatch)
    _one_line_error(capsys, _train(out, "--data", tiny_data), out, "is a file, not a folder")
    _one_line_error(capsys, _train(out / "sub", "--data", tiny_data), out)  # NotADirectory
    _one_line_error(capsys, ["reproduce", "robot2d", "--out", out, "--epochs", "1"], out)
    assert out.read_text() == "mine"


def test_json_that_is_a_folder(tmp_path, capsys):
    # the checkpoint does not exist: the --json check comes first, before any loading
    (tmp_path / "metrics").mkdir()
    _one_line_error(capsys, _eval(tmp_path / "none", "--json", tmp_path / "metrics"),
                    "--json", "is a folder")
    _one_line_error(capsys, ["eval", "driving", "--checkpoint", tmp_path / "none", "--json",
                             tmp_path / "metrics"], "--json", "is a folder")
    (tmp_path / "f").write_text("")
    _one_line_error(capsys, _eval(tmp_path / "none", "--json", tmp_path / "f" / "m.json"),
                    "is a file, not a folder")


def _forbid_training(monkeypatch):
    import abnet.train._api as api

    def no(*args, **kwargs):
        raise AssertionError("training started before the output was checked")

    monkeypatch.setattr(api, "fit", no)
    monkeypatch.setattr(api, "generate_data", no)


def test_permission_denied(tmp_path, capsys, tiny_data, monkeypatch):
    locked = tmp_path / "locked"
    real = pathlib.Path.mkdir

    def mkdir(self, *args, **kwargs):  # what a folder without write permission answers
        if str(self).startswith(str(locked)):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "mkdir", mkdir)
    _forbid_training(monkeypatch)
    _one_line_error(capsys, _train(locked / "run", "--data", tiny_data), "Permission denied",
                    locked)


@pytest.mark.parametrize(
    "failure",
    [RuntimeError("[enforce fail at inline_container.cc:603] . PytorchStreamWriter failed "
                  "writing file data/0: file write failed"),
     OSError(errno.ENOSPC, "No space left on device")],
    ids=["torch-runtime-error", "enospc"],
)
def test_disk_full_while_writing_the_checkpoint(tmp_path, capsys, tiny_data, monkeypatch,
                                                failure):
    def full(obj, handle, *args, **kwargs):
        handle.write(b"PK\x03\x04partial")
        raise failure

    monkeypatch.setattr(torch, "save", full)
    out = tmp_path / "run"
    _one_line_error(capsys, _train(out, "--data", tiny_data), "checkpoint" if isinstance(
        failure, RuntimeError) else "No space left on device")
    monkeypatch.undo()
    assert sorted(p.name for p in out.iterdir()) == []  # no partial file, no lock left


def test_truncated_driving_episode(tmp_path, capsys):
    data = tmp_path / "episodes"
    data.mkdir()
    (data / "episode_00000.pt").write_bytes(_saved_bytes()[:300])
    _one_line_error(capsys, ["train", "driving", "--model", "bnet", "--data", data, "--out",
                             tmp_path / "out", "--epochs", "1", "--no-progress"],
                    f"cannot read the driving episodes in {data}")


# ------------------------------------------------------ outputs never overwrite the inputs

def test_output_that_is_the_input(tmp_path, capsys, tiny_data, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    checkpoint = run / "checkpoint.pt"
    checkpoint.write_bytes(b"weights")
    link = tmp_path / "link.json"
    link.symlink_to(checkpoint)
    _forbid_training(monkeypatch)
    for given, out in ((checkpoint, checkpoint), (run, checkpoint), (checkpoint, link),
                       (run, run / "." / "checkpoint.pt")):
        _one_line_error(capsys, _eval(given, "--json", out), "--json", "is the input")
        _one_line_error(capsys, ["eval", "driving", "--checkpoint", given, "--json", out],
                        "--json", "is the input")
        _one_line_error(capsys, ["export", "--checkpoint", given, "--format", "pt2", "--out",
                                 out], "--out", "is the input")
    assert checkpoint.read_bytes() == b"weights"
    data = tmp_path / "data.npz"
    data.write_bytes(tiny_data.read_bytes())
    _one_line_error(capsys, _train(data, "--data", data), "--out", "is the input")
    _one_line_error(capsys, _train(data, "--data", tiny_data, "--valid", data), "--out",
                    "is the input")
    _one_line_error(capsys, ["reproduce", "robot2d", "--out", data, "--data", data], "--out",
                    "is the input")
    assert data.read_bytes() == tiny_data.read_bytes()


# ---------------------------------------------------- --option values: their declared type

@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        ("learn_H=yes", "learn_H='yes' of model 'bnet-up': expected a bool"),
        ("learn_H=2", "learn_H=2 of model 'bnet-up': expected a bool"),
        ("penalty_scale=true", "penalty_scale=True of model 'bnet-up': expected a float"),
        ("penalty_scale=big", "penalty_scale='big' of model 'bnet-up': expected a float"),
        ("grid=1.5", "grid=1.5 of model 'bnet-up': expected an int"),
        ("dropout=0.1", "--option dropout: not an option of model 'bnet-up'; its options: "
         "constant_lower, grid, input_subsets, learn_H, penalty_scale"),
    ],
    ids=["bool-word", "bool-int", "float-bool", "float-word", "int-float", "unknown"],
)
def test_option_of_the_wrong_type(capsys, monkeypatch, tmp_path, option, fragment):
    _forbid_training(monkeypatch)
    _one_line_error(capsys, ["train", "robot2d", "--model", "bnet-up", "--out", tmp_path,
                             "--option", option], "--option", fragment)


@pytest.mark.parametrize(
    ("text", "value"),
    [("False", False), ("false", False), ("0", False), ("True", True), ("true", True),
     ("1", True)],
)
def test_bool_option_words(monkeypatch, tmp_path, text, value):
    import abnet.train._api as api

    seen = {}

    def record(*args, **kwargs):
        seen.update(kwargs["options"])
        raise ValueError("stop here")

    monkeypatch.setattr(api, "train", record)
    monkeypatch.setattr("abnet.train.train", record)
    assert main(["train", "robot2d", "--model", "bnet-up", "--out", str(tmp_path),
                 "--option", f"learn_H={text}"]) == 2
    assert seen == {"learn_H": value} and type(seen["learn_H"]) is bool


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        ("batch_norm=no", "batch_norm='no' of model 'bnet': expected a bool"),
        ("dropout=NaN", "dropout=nan of model 'bnet': expected a finite number"),
        ("formulation=foo", "formulation must be one of"),
        ("dropuot=0.1", "--option dropuot: not an option of model 'bnet'"),
    ],
    ids=["bool-word", "nan", "choice", "unknown"],
)
def test_driving_option_refused_before_any_data(capsys, monkeypatch, tmp_path, option,
                                                fragment):
    # batch_norm=no used to build a model with batch norm (a non-empty string is true);
    # an unknown name failed with a TypeError after the NMPC data were generated
    import abnet.train._driving as driving

    def no(*args, **kwargs):
        raise AssertionError("data generation started before the options were checked")

    monkeypatch.setattr(driving, "_fit_driving", no)
    _one_line_error(capsys, ["train", "driving", "--model", "bnet", "--out", tmp_path / "run",
                             "--option", option], "--option", fragment)
    assert not (tmp_path / "run").exists()


# ------------------------------------------------- numbers out of range, the other task's flags

@pytest.mark.parametrize(("argv", "fragment"), [
    (["train", "robot2d", "--model", "e2e", "--out", "x", "--lr", "inf"],
     "argument --lr: expected a finite number > 0, got inf"),
    (["train", "robot2d", "--model", "e2e", "--out", "x", "--lr", "abc"],
     "argument --lr: expected a number, got 'abc'"),
    (["train", "robot2d", "--model", "e2e", "--out", "x", "--seed", "-1"],
     "argument --seed: expected an integer in [0, 2**63), got -1"),
    (["train", "robot2d", "--model", "e2e", "--out", "x", "--seed", "99999999999999999999999"],
     "argument --seed: expected an integer in [0, 2**63)"),
    (["eval", "robot2d", "--checkpoint", "x", "--seed", "-3"], "argument --seed"),
    (["reproduce", "robot2d", "--seed", str(2**63)], "argument --seed"),
    (["eval", "robot2d", "--checkpoint", "x", "--noise", "nan"],
     "argument --noise: expected a finite number >= 0, got nan"),
    (["eval", "robot2d", "--checkpoint", "x", "--noise", "-1"], "argument --noise"),
    (["train", "driving", "--model", "bnet", "--out", "x", "--val-fraction", "1.5"],
     "argument --val-fraction: expected a number in [0, 1), got 1.5"),
], ids=["lr-inf", "lr-word", "seed-negative", "seed-beyond-int64", "eval-seed", "reproduce-seed",
        "noise-nan", "noise-negative", "val-fraction"])
def test_numbers_out_of_range(tmp_path, monkeypatch, capsys, argv, fragment):
    """--lr inf trained into a non-finite-parameter stop; a huge --seed ended in 'Overflow when
    unpacking long long'; --noise nan was refused naming 'level', not --noise."""
    monkeypatch.chdir(tmp_path)  # (a run that were not refused would write ./x)
    _parse_error(capsys, argv, fragment)


@pytest.mark.parametrize(("task", "flags", "fragment"), [
    ("robot2d", ["--val-fraction", "0.5"], "--val-fraction: for the driving task(s), not robot2d"),
    ("manipulator", ["--episodes", "3", "--seq-len", "4"],
     "--episodes, --seq-len: for the driving task(s), not manipulator"),
    ("driving", ["--dagger", "2"], "--dagger: for the robot (robot2d, manipulator) task(s), not "
     "driving"),
    ("driving", ["--trajectories", "5"], "--trajectories: for the robot"),
], ids=["robot2d-val-fraction", "manipulator-episodes", "driving-dagger", "driving-trajectories"])
def test_flags_of_the_other_task_are_refused(tmp_path, capsys, task, flags, fragment):
    """They were silently ignored (a robot2d run with --val-fraction 1.5 trained with exit 0)."""
    model = "bnet"
    _one_line_error(capsys, ["train", task, "--model", model, "--out", tmp_path / "o",
                             "--no-progress", *flags], fragment)
    assert not (tmp_path / "o").exists()
