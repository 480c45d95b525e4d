"""Run folders that other users can write (abnet/checkpoint/_lock.py, _files.py).

A file planted in a shared ``--out`` (a symbolic or hard link, a FIFO) under the lock's name or
an atomic write's name must never be written through: the target keeps its bytes and the run
refuses with one line naming the file, or writes beside the link.
"""

import os
import stat

import pytest

from abnet.checkpoint import LOCK_NAME, atomic_write_text, run_lock, save_checkpoint
from abnet.cli import main

pytestmark = pytest.mark.skipif(os.name != "posix", reason="POSIX file modes and links")


@pytest.fixture
def shared(tmp_path):
    """A world-writable sticky folder (like /tmp) and a file of the victim outside it."""
    folder = tmp_path / "shared"
    folder.mkdir()
    folder.chmod(0o1777)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    return folder, victim


def test_a_symlink_planted_as_the_lock_is_refused_and_its_target_untouched(shared):
    folder, victim = shared
    (folder / LOCK_NAME).symlink_to(victim)
    with pytest.raises(ValueError, match=rf"lock file .*{LOCK_NAME} is a symbolic link") as err:
        with run_lock(folder):
            pass
    assert "\n" not in str(err.value)
    assert victim.read_text() == "precious\n"
    assert (folder / LOCK_NAME).is_symlink()


def test_a_dangling_symlink_as_the_lock_creates_nothing(shared):
    folder, victim = shared
    target = victim.with_name("created-by-the-run")
    (folder / LOCK_NAME).symlink_to(target)
    with pytest.raises(ValueError, match="is a symbolic link"), run_lock(folder):
        pass
    assert not target.exists()


def test_a_hard_link_or_fifo_planted_as_the_lock_is_refused(shared):
    folder, victim = shared
    os.link(victim, folder / LOCK_NAME)
    with pytest.raises(ValueError, match="has 2 hard links"), run_lock(folder):
        pass
    assert victim.read_text() == "precious\n"
    os.unlink(folder / LOCK_NAME)
    os.mkfifo(folder / LOCK_NAME)
    with pytest.raises(ValueError, match="is not a regular file"), run_lock(folder):
        pass


def test_the_lock_file_is_private_and_an_existing_one_is_not_truncated_at_open(tmp_path):
    with run_lock(tmp_path):
        mode = os.stat(tmp_path / LOCK_NAME).st_mode
        assert stat.S_IMODE(mode) == 0o600
        assert b"pid" in (tmp_path / LOCK_NAME).read_bytes()
    (tmp_path / LOCK_NAME).write_text("left by a killed run")
    (tmp_path / LOCK_NAME).chmod(0o600)
    with run_lock(tmp_path):  # a stale lock file of this user is reused
        assert b"pid" in (tmp_path / LOCK_NAME).read_bytes()
    assert not (tmp_path / LOCK_NAME).exists()


def test_atomic_writes_replace_a_planted_link_and_never_write_through_it(shared):
    folder, victim = shared
    (folder / "eval.json").symlink_to(victim)
    (folder / "checkpoint.pt").symlink_to(victim)
    atomic_write_text(folder / "eval.json", "{}\n")
    save_checkpoint({"a": 1}, folder)
    assert victim.read_text() == "precious\n"
    for name in ("eval.json", "checkpoint.pt"):
        assert not (folder / name).is_symlink() and (folder / name).is_file()
    assert (folder / "eval.json").read_text() == "{}\n"


def test_temp_names_planted_as_links_are_skipped_and_not_followed(shared, monkeypatch):
    import tempfile

    folder, victim = shared
    names = iter(["planted1", "planted1", "fresh123"])
    monkeypatch.setattr(tempfile, "_get_candidate_names", lambda: names)
    (folder / ".eval.json.planted1.tmp").symlink_to(victim)
    atomic_write_text(folder / "eval.json", "{}\n")
    assert victim.read_text() == "precious\n"
    assert (folder / "eval.json").read_text() == "{}\n"
    with run_lock(folder):  # the cleanup of temp files leaves a link (and its target) alone
        pass
    assert (folder / ".eval.json.planted1.tmp").is_symlink()
    assert victim.read_text() == "precious\n"


def test_cli_train_into_a_shared_out_with_a_planted_lock(shared, capsys):
    folder, victim = shared
    (folder / LOCK_NAME).symlink_to(victim)
    code = main(["train", "robot2d", "--model", "e2e", "--epochs", "1", "--trajectories", "2",
                 "--out", str(folder), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1
    assert "is a symbolic link" in err and LOCK_NAME in err
    assert victim.read_text() == "precious\n"


def _foreign(path, monkeypatch):
    """Make ``path`` (a link or folder) look like another user's."""
    from abnet.checkpoint import _folders

    if os.geteuid() == 0:
        os.lchown(path, 4242, 4242)
    else:  # every file of this user now looks like someone else's
        monkeypatch.setattr(_folders, "_uid", lambda: os.geteuid() + 1)


def test_an_out_symlink_of_another_user_is_not_followed(shared, monkeypatch):
    folder, victim = shared
    target = victim.parent / "victim-folder"
    target.mkdir()
    (folder / "run").symlink_to(target)
    _foreign(folder / "run", monkeypatch)
    with pytest.raises(ValueError, match=r"run is a symbolic link of another user") as err:
        with run_lock(folder / "run"):
            pass
    assert "\n" not in str(err.value)
    assert list(target.iterdir()) == []


def test_an_out_symlink_of_ones_own_is_followed(tmp_path):
    target = tmp_path / "big-disk" / "run"
    target.mkdir(parents=True)
    (tmp_path / "run").symlink_to(target)
    with run_lock(tmp_path / "run" / "sub"):
        assert (target / "sub" / LOCK_NAME).is_file()
    save_checkpoint({"a": 1}, tmp_path / "run")
    assert (target / "checkpoint.pt").is_file()


def test_a_folder_squatted_in_a_shared_place_or_open_to_all_is_refused(shared, monkeypatch):
    folder, _ = shared
    (folder / "run").mkdir()
    (folder / "run").chmod(0o755)
    _foreign(folder / "run", monkeypatch)
    with pytest.raises(ValueError, match=r"run belongs to another user .* every user may write"):
        with run_lock(folder / "run"):
            pass
    assert not (folder / "run" / LOCK_NAME).exists()
    monkeypatch.undo()
    open_folder = folder.parent / "open"
    open_folder.mkdir()
    open_folder.chmod(0o777)  # no sticky bit: anyone may rename what is in it
    with pytest.raises(ValueError, match=r"open may be written by every user and has no sticky"):
        with run_lock(open_folder / "run"):
            pass
    assert not (open_folder / "run").exists()


def test_cli_outputs_through_another_users_link_are_one_line_errors(shared, monkeypatch,
                                                                    capsys):
    folder, victim = shared
    target = victim.parent / "victim-folder"
    target.mkdir()
    (folder / "res").symlink_to(target)
    _foreign(folder / "res", monkeypatch)
    for argv in (["eval", "robot2d", "--checkpoint", "pretrained:robot2d/bnet", "--runs", "1",
                  "--json", str(folder / "res" / "m.json")],
                 ["export", "--checkpoint", "pretrained:robot2d/bnet", "--format", "pt2",
                  "--out", str(folder / "res" / "p.pt2")],
                 ["train", "robot2d", "--model", "e2e", "--trajectories", "2", "--out",
                  str(folder / "res"), "--no-progress"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert "symbolic link of another user" in err, err
    assert list(target.iterdir()) == []


def test_tensorboard_never_writes_through_a_planted_link(shared, monkeypatch):
    pytest.importorskip("tensorboard")
    import socket

    from tensorboard.summary.writer import event_file_writer

    from abnet.train._logs import RunLog

    folder, victim = shared
    run = folder / "run"
    (run / "tensorboard").mkdir(parents=True)
    # the writer's own name for its file is predictable: time, host, pid and a counter
    monkeypatch.setattr(event_file_writer.time, "time", lambda: 1.8e9)
    for count in range(4):
        name = f"events.out.tfevents.{1800000000:010d}.{socket.gethostname()}.{os.getpid()}" \
            f".{count}"
        (run / "tensorboard" / name).symlink_to(victim)
    log = RunLog(run, tensorboard=True)
    log.start([{"epoch": 1, "train_loss": 0.5, "val_loss": None, "seconds": 1.0}])
    log.close()
    monkeypatch.undo()
    assert victim.read_text() == "precious\n"
    written = [p for p in (run / "tensorboard").iterdir() if not p.is_symlink()]
    assert len(written) == 1 and written[0].stat().st_size > 0
    assert len(written[0].name.rsplit(".", 1)[-1]) == 16  # the random suffix


def test_tensorboard_folder_planted_as_a_link_or_open_to_all_is_refused(shared):
    pytest.importorskip("tensorboard")
    from abnet.train._logs import RunLog

    folder, victim = shared
    target = victim.parent / "victim-folder"
    target.mkdir()
    for planted in ("link", "open"):
        run = folder / planted
        run.mkdir()
        if planted == "link":
            (run / "tensorboard").symlink_to(target)
        else:
            (run / "tensorboard").mkdir()
            (run / "tensorboard").chmod(0o777)
        with pytest.raises(ValueError, match="TensorBoard folder .* (is a symbolic link|may be "
                           "written by every user)"):
            RunLog(run, tensorboard=True).start([])
    assert list(target.iterdir()) == []
