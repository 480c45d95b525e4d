"""Bad input to the ``abnet`` command: every case is one ``error:`` line on stderr, exit 2.

Each case names what it feeds the CLI and a fragment the message must hold (the file or
option at fault). Nothing here trains for more than one epoch on a few samples.
"""

import errno
import os
import pathlib
import pickle
import shutil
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


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A robot2d run folder: one epoch on two generated trajectories (tests change copies)."""
    run = tmp_path_factory.mktemp("trained") / "run"
    assert main([str(a) for a in _train(run, "--trajectories", "2")]) == 0
    return run


@pytest.fixture
def run_copy(tiny_run, tmp_path):
    return pathlib.Path(shutil.copytree(tiny_run, tmp_path / "run"))


@pytest.fixture
def shipped(tmp_path, monkeypatch):
    """A copy of the shipped pretrained policies that ``pretrained:NAME`` resolves to."""
    import abnet.train._pretrained as pretrained

    root = pathlib.Path(shutil.copytree(pretrained.PRETRAINED_DIR, tmp_path / "pretrained"))
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", root)
    return root


def _contents(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _forbid_reproduce(monkeypatch):
    import abnet.reproduce

    def no(*args, **kwargs):
        raise AssertionError("reproduce started before the output was checked")

    monkeypatch.setattr(abnet.reproduce, "reproduce", no)


def _export(source, out):
    return ["export", "--checkpoint", source, "--format", "pt2", "--check", "0", "--out", out]


def test_eval_json_never_replaces_the_run_folder(tmp_path, capsys, run_copy):
    # --json over the run's data.npz used to exit 0: the run could no longer be evaluated
    before = _contents(run_copy)
    alias = tmp_path / "alias"
    alias.symlink_to(run_copy)
    for checkpoint in (run_copy, run_copy / "checkpoint.pt", alias):
        for name in ("data.npz", "metrics.csv", "loss.png", "train_summary.json"):
            _one_line_error(capsys, _eval(checkpoint, "--json", alias / name), "--json",
                            "is the input", name)
    _one_line_error(capsys, ["eval", "driving", "--checkpoint", run_copy, "--json",
                             run_copy / "data.npz"], "--json", "is the input")
    assert _contents(run_copy) == before
    assert main([str(a) for a in _eval(run_copy, "--json", run_copy / "eval.json")]) == 0


def test_eval_json_never_replaces_a_pretrained_policy(tmp_path, capsys, shipped, tiny_data):
    before = _contents(shipped)
    cards = tmp_path / "cards"
    cards.symlink_to(shipped / "robot2d")
    for out in (shipped / "robot2d" / "abnet-10.json", cards / "abnet-10.safetensors"):
        _one_line_error(capsys, _eval("pretrained:robot2d/abnet-10", "--test-data", tiny_data,
                                      "--json", out), "--json", "is the input", "abnet-10.")
    assert _contents(shipped) == before


def test_eval_json_never_replaces_the_other_mat_file(tmp_path, capsys, tiny_data):
    # eval reads an authors' *_train.mat / *_valid.mat pair together
    from scipy.io import savemat

    with np.load(tiny_data) as z:
        matrix = np.hstack([z["inputs"], z["labels"]])
    every_tenth = np.arange(len(matrix)) % 10 == 0  # the authors' split of one stacked file
    train, valid = tmp_path / "d_train.mat", tmp_path / "d_valid.mat"
    savemat(train, {"data": matrix[~every_tenth]})
    savemat(valid, {"data": matrix[every_tenth]})
    before = valid.read_bytes()
    _one_line_error(capsys, _eval("pretrained:robot2d/bnet", "--test-data", train, "--json",
                                  valid), "--json", "is the input", valid)
    assert valid.read_bytes() == before


def test_export_out_never_replaces_what_it_reads(capsys, run_copy, shipped):
    before = _contents(run_copy), _contents(shipped)
    for source, out in ((run_copy, run_copy / "data.npz"),
                        (run_copy / "checkpoint.pt", run_copy / "metrics.csv"),
                        ("pretrained:robot2d/abnet-10", shipped / "robot2d" / "abnet-10.json"),
                        ("pretrained:robot2d/bnet", shipped / "robot2d" / "bnet.safetensors")):
        _one_line_error(capsys, _export(source, out), "--out", "is the input", out.name)
    assert (_contents(run_copy), _contents(shipped)) == before


def test_pretrained_lists_the_policy_eval_and_export_were_pointed_at(capsys, shipped,
                                                                     tiny_data):
    # `abnet eval ... --json <the card>` used to exit 0 and the policy left `abnet pretrained`
    assert main(["pretrained", "--json"]) == 0
    listed = capsys.readouterr().out
    folder = shipped / "robot2d"
    main([str(a) for a in _eval("pretrained:robot2d/abnet-10", "--test-data", tiny_data,
                                "--json", folder / "abnet-10.json")])
    main([str(a) for a in _export("pretrained:robot2d/bnet", folder / "bnet.json")])
    capsys.readouterr()
    assert main(["pretrained", "--json"]) == 0
    assert capsys.readouterr().out == listed


def test_nothing_is_written_inside_the_installed_package(tmp_path, capsys, monkeypatch,
                                                         tiny_data):
    import abnet

    package = pathlib.Path(abnet.__file__).resolve().parent
    site = tmp_path / "site"
    site.symlink_to(package)
    stem = f"_abnet_test_{os.getpid()}"  # no such name there: anything of it was written here
    card = package / "pretrained" / "robot2d" / "abnet-10.json"
    shipped_card = card.read_bytes()
    _forbid_training(monkeypatch)
    _forbid_reproduce(monkeypatch)
    policy = ("pretrained:robot2d/abnet-10", "--test-data", tiny_data)
    cases = [
        (_eval(*policy, "--json", card), "--json", card),
        (_eval(*policy, "--json", package / f"{stem}.json"), "--json", f"{stem}.json"),
        (_eval(*policy, "--json", site / "pretrained" / f"{stem}.json"), "--json", site),
        (["eval", "driving", "--checkpoint", tmp_path / "none", "--json",
          site / f"{stem}.json"], "--json", stem),
        (_export("pretrained:robot2d/abnet-10", package / f"{stem}.pt2"), "--out", stem),
        (_train(site / stem, "--data", tiny_data), "--out", stem),
        (["reproduce", "robot2d", "--out", package / stem], "--out", stem),
    ]
    try:
        for argv, option, shown in cases:
            _one_line_error(capsys, argv, option, shown, "inside the installed abnet package")
    finally:
        if card.read_bytes() != shipped_card:  # (only when the check failed)
            card.write_bytes(shipped_card)
        for path in package.rglob(f"*{stem}*"):
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    assert not list(package.rglob(f"*{stem}*"))


def test_train_out_never_holds_what_it_reads(tmp_path, capsys, monkeypatch, tiny_data):
    import abnet.train._driving as driving

    def no(*args, **kwargs):
        raise AssertionError("training started before the output was checked")

    _forbid_training(monkeypatch)
    monkeypatch.setattr(driving, "_fit_driving", no)
    folder = tmp_path / "folder"
    folder.mkdir()
    data = folder / "data.npz"  # the name of the data train generates into --out
    data.write_bytes(tiny_data.read_bytes())
    alias = tmp_path / "alias"
    alias.symlink_to(folder)
    for argv in (_train(folder, "--data", data), _train(alias, "--data", data),
                 _train(folder, "--data", tiny_data, "--valid", alias / "data.npz")):
        _one_line_error(capsys, argv, "--out", "holds the input", "data.npz")
    out = tmp_path / "out"
    out.mkdir()
    (out / "checkpoint.pt").symlink_to(tiny_data)
    _one_line_error(capsys, _train(out, "--data", tiny_data), "--out", "checkpoint.pt",
                    tiny_data)
    episodes = tmp_path / "episodes"
    episodes.mkdir()
    _one_line_error(capsys, ["train", "driving", "--model", "bnet", "--data", episodes,
                             "--out", episodes, "--no-progress"], "--out", "is the input")
    assert data.read_bytes() == tiny_data.read_bytes()
    mine = folder / "mine.npz"  # beside the outputs under a name train does not write: read
    mine.write_bytes(tiny_data.read_bytes())
    with pytest.raises(AssertionError, match="training started"):
        main([str(a) for a in _train(folder, "--data", mine)])


def test_reproduce_out_never_holds_what_it_reads(tmp_path, capsys, monkeypatch, tiny_data):
    _forbid_reproduce(monkeypatch)
    out = tmp_path / "repro"
    (out / "models").mkdir(parents=True)
    for data in (out / "mine.npz", out / "models" / "mine.npz"):
        data.write_bytes(tiny_data.read_bytes())
        _one_line_error(capsys, ["reproduce", "robot2d", "--out", out, "--data", data],
                        "--out", "holds the input", data)
    monkeypatch.chdir(tmp_path)  # the default --out: runs/robot2d
    cached = pathlib.Path("runs", "robot2d", "data.npz")
    cached.parent.mkdir(parents=True)
    cached.write_bytes(tiny_data.read_bytes())
    _one_line_error(capsys, ["reproduce", "robot2d", "--data", cached], "--out",
                    "holds the input", cached)


@pytest.mark.parametrize(("argv", "fragment"), [
    (["train", "robot2d", "--model", "bnet-up", "--option", "grid=2", "--option", "grid=3"],
     "--option grid is given 2 times (grid=2, grid=3)"),
    (["train", "robot2d", "--model", "bnet-up", "--option", "grid=2", "--option",
      "learn_H=true", "--option", "grid=2"], "--option grid is given 2 times"),
    (["train", "driving", "--model", "bnet", "--option", "dropout=0.1", "--option",
      "dropout=0.2"], "--option dropout is given 2 times (dropout=0.1, dropout=0.2)"),
], ids=["robot", "robot-same-value", "driving"])
def test_repeated_option_is_refused(tmp_path, capsys, monkeypatch, argv, fragment):
    """The last value was kept silently."""
    import abnet.train._driving as driving

    def no(*args, **kwargs):
        raise AssertionError("training started before the options were checked")

    _forbid_training(monkeypatch)
    monkeypatch.setattr(driving, "_fit_driving", no)
    _one_line_error(capsys, [*argv, "--out", tmp_path / "run", "--no-progress"], fragment)
    assert not (tmp_path / "run").exists()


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
