"""SIGINT / SIGTERM end a command with one line on stderr, status 130 / 143, resumable."""

import os
import signal
import subprocess
import sys
import time

import pytest

import abnet.cli as cli
from abnet.checkpoint import LOCK_NAME


def _interrupting(sig):
    def command(args):
        if sig == signal.SIGINT:
            raise KeyboardInterrupt
        os.kill(os.getpid(), sig)  # the handler raises in this thread
        time.sleep(5)
        raise AssertionError("SIGTERM did not interrupt")
    return command


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("argv", [["eval", "robot2d", "--checkpoint", "x"],
                                  ["reproduce", "robot2d"],
                                  ["export", "--checkpoint", "x", "--format", "pt2", "--out",
                                   "y.pt2"]])
def test_one_line_and_status(monkeypatch, capsys, argv, sig, status):
    monkeypatch.setattr(cli, f"_cmd_{argv[0]}", _interrupting(sig))
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(argv) == status
    assert capsys.readouterr().err == "interrupted\n"
    assert signal.getsignal(signal.SIGTERM) is before  # restored for the caller


class _SignalledWhileNamed:
    """A descriptor whose ``__set_name__`` is cut short by a signal (as a lazy import can be)."""

    def __set_name__(self, owner, name):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)


def _interrupted_inside_a_class_body(args):
    class Late:  # noqa: F841 - Python 3.11 wraps the handler's exception in a RuntimeError
        entry = _SignalledWhileNamed()
    raise AssertionError("SIGTERM did not interrupt")


def test_a_signal_re_raised_as_another_error_is_still_an_interrupt(monkeypatch, capsys):
    monkeypatch.setattr(cli, "_cmd_export", _interrupted_inside_a_class_body)
    argv = ["export", "--checkpoint", "x", "--format", "pt2", "--out", "y.pt2"]
    assert cli.main(argv) == 143
    assert capsys.readouterr().err == "interrupted\n"


def test_an_error_without_a_signal_is_not_an_interrupt(monkeypatch, capsys):
    def broken(args):
        raise RuntimeError("a bug")
    monkeypatch.setattr(cli, "_cmd_export", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["export", "--checkpoint", "x", "--format", "pt2", "--out", "y.pt2"])


def test_train_without_a_checkpoint_yet(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(cli, "_cmd_train", _interrupting(signal.SIGTERM))
    argv = ["train", "robot2d", "--model", "e2e", "--out", str(tmp_path / "run")]
    assert cli.main(argv) == 143
    assert capsys.readouterr().err == f"interrupted: no checkpoint was written in " \
        f"{tmp_path / 'run'} yet\n"


def _start(out, *extra):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "abnet", "train", "robot2d", "--model", "e2e",
           "--trajectories", "2", "--out", str(out), "--no-progress", *extra]
    # a shell without job control starts background commands with SIGINT ignored
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.mark.slow  # measured 15-40 s each on 2 shared cores (data generation, then training)
@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_train_interrupted_then_resumed(tmp_path, sig, status):
    out = tmp_path / "run"
    proc = _start(out, "--epochs", "100000")
    deadline = time.monotonic() + 300
    while not (out / "checkpoint.pt").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    assert err == f"interrupted: the run in {out} can be resumed with --resume\n"
    names = sorted(p.name for p in out.iterdir())
    assert LOCK_NAME not in names and not [n for n in names if n.endswith(".tmp")], names
    done = len((out / "metrics.csv").read_text().splitlines()) - 1
    resumed = _start(out, "--epochs", str(done + 2), "--resume")
    stdout, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert f'"epochs": {done + 2}' in stdout and '"resumed_from": ' in stdout


@pytest.mark.slow  # measured about 25 s on 2 shared cores
def test_reproduce_ctrl_c_stops_its_workers_quietly(tmp_path):
    out = tmp_path / "repro"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "abnet", "reproduce", "robot2d", "--quick", "--out", str(out),
           "--epochs", "200", "--trajectories", "4", "--workers", "2"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while not list(out.glob("models/*/plan.json")):  # the pool is starting
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    time.sleep(3)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.endswith("\ninterrupted\n") and "Traceback" not in err, err


# ------------------------------------------------- the real command, signalled from outside

# runs the command line as `python -m abnet` does, with the named function wrapped so that it
# first creates the file $ABNET_TEST_MARK: the test then knows the command is at work
_MARKED = """
import importlib, os, sys
module, name = os.environ["ABNET_TEST_WRAP"].rsplit(".", 1)
module = importlib.import_module(module)
real = getattr(module, name)
def marked(*args, **kwargs):
    open(os.environ["ABNET_TEST_MARK"], "w").close()
    return real(*args, **kwargs)
setattr(module, name, marked)
from abnet.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _launch(argv, wrap=None, mark=None):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    if wrap is None:
        cmd = [sys.executable, "-m", "abnet", *argv]
    else:
        env.update(ABNET_TEST_WRAP=wrap, ABNET_TEST_MARK=str(mark))
        cmd = [sys.executable, "-c", _MARKED, *argv]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _signalled(proc, sig, mark=None, wait=0.0):
    deadline = time.monotonic() + 120
    while mark is not None and not mark.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    time.sleep(wait)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


_EVAL = ["eval", "robot2d", "--checkpoint", "pretrained:robot2d/bnet", "--runs", "100000"]


@pytest.mark.parametrize(("sig", "status", "wait"), [(signal.SIGINT, 130, 0.3),
                                                     (signal.SIGTERM, 143, 1.5)])
def test_a_signal_while_the_command_starts(sig, status, wait):
    # during Python's imports of torch: a Ctrl-C there used to end in a KeyboardInterrupt
    # traceback (or an AttributeError of a half-imported torch), SIGTERM in status -15, and
    # a signal caught inside an import was lost (the command went on)
    code, err = _signalled(_launch(_EVAL), sig, wait=wait)
    assert (code, err) == (status, "interrupted\n")


# measured 4-6 s each on 2 shared cores: one signal of each command in the fast suite
@pytest.mark.parametrize(("sig", "status"), [pytest.param(signal.SIGINT, 130,
                                                          marks=pytest.mark.slow),
                                             (signal.SIGTERM, 143)])
def test_eval_interrupted_while_it_runs(tmp_path, sig, status):
    mark = tmp_path / "working"
    proc = _launch([*_EVAL, "--json", str(tmp_path / "m.json")], "abnet.eval.evaluate", mark)
    code, err = _signalled(proc, sig, mark, wait=0.5)
    assert (code, err) == (status, "interrupted\n")
    assert list(tmp_path.iterdir()) == [mark]  # no metrics file, no temporary file


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130),
                                             pytest.param(signal.SIGTERM, 143,
                                                          marks=pytest.mark.slow)])
def test_export_interrupted_while_it_runs(tmp_path, sig, status):
    mark, out = tmp_path / "working", tmp_path / "policy.pt2"
    out.write_bytes(b"the previous export")
    proc = _launch(["export", "--checkpoint", "pretrained:robot2d/bnet", "--format", "pt2",
                    "--out", str(out), "--check", "100000"], "abnet.export.export_policy", mark)
    code, err = _signalled(proc, sig, mark, wait=1.0)
    assert (code, err) == (status, "interrupted\n")
    assert out.read_bytes() == b"the previous export"  # the old file is kept
    left = sorted(p.name for p in tmp_path.iterdir())
    assert not [n for n in left if ".tmp" in n], left


@pytest.mark.slow  # measured about 20 s on 2 shared cores (two ranks start, generate, train)
def test_torchrun_sigterm_ends_the_workers_and_the_run_resumes(tmp_path):
    import shutil

    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    if torchrun is None:
        pytest.skip("torchrun not installed")
    out = tmp_path / "ddp"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "OMP_NUM_THREADS": "1"}
    cmd = [torchrun, "--standalone", "--nproc_per_node", "2", "-m", "abnet", "train",
           "robot2d", "--model", "e2e", "--trajectories", "2", "--epochs", "100000", "--out",
           str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    deadline = time.monotonic() + 300
    while not (out / "checkpoint.pt").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)  # to the launcher, which passes it on to the workers
    _, err = proc.communicate(timeout=120)
    # the workers: one line (rank 0); the launcher's own SignalException is torch's
    assert err.count(f"interrupted: the run in {out} can be resumed with --resume\n") == 1
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp") or p.name == LOCK_NAME]
    done = len((out / "metrics.csv").read_text().splitlines()) - 1
    resumed = _start(out, "--epochs", str(done + 1), "--resume")
    stdout, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert f'"resumed_from": {done}' in stdout
