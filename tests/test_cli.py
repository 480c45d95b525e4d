import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from abnet.cli import main
from abnet.train import load_checkpoint, load_policy, parameter_digest


def _train(out, *extra):
    return main(["train", "robot2d", "--model", "abnet", "--heads", "2", "--epochs", "1",
                 "--trajectories", "2", "--out", str(out), "--no-progress", *extra])


def test_train_then_eval_smoke(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["model"] == "abnet" and summary["heads"] == 2 and summary["epochs"] == 1
    assert (out / "checkpoint.pt").is_file() and (out / "data.npz").is_file()
    state = load_checkpoint(out)
    assert state["epoch"] == 1 and state["finalized"]
    assert len(state["metadata"]["stats_mean"]) == 5  # normalisation stats travel along
    js = tmp_path / "m.json"
    assert main(["eval", "robot2d", "--checkpoint", str(out), "--runs", "3", "--steps", "12",
                 "--noise", "0", "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    for key in ("mse", "mse_std", "safety", "conservativeness_mean", "conservativeness_std",
                "u1_uncertainty", "u2_uncertainty", "crash_rate", "goal_rate", "noise",
                "noise_mode", "shared_noise", "model"):
        assert key in rep
    # no noise, deterministic model: all runs coincide
    assert rep["u1_uncertainty"] == 0.0
    assert rep["conservativeness_std"] == pytest.approx(0.0, abs=1e-9)
    assert rep["runs"] == 3 and rep["steps"] == 12 and rep["model"] == "abnet"
    assert main(["eval", "robot2d", "--checkpoint", str(out), "--runs", "3", "--steps", "12",
                 "--noise-mode", "gaussian", "--noise-draws", "per-member", "--json",
                 str(js)]) == 0
    rep = json.loads(js.read_text())
    assert rep["noise_mode"] == "gaussian" and rep["shared_noise"] is False
    assert rep["u1_uncertainty"] > 0.0
    assert "SAFETY" in capsys.readouterr().out


def test_resume_via_cli_matches_and_errors(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out) == 0
    digest = parameter_digest(load_policy(out).policy)
    # resuming a finished run changes nothing
    assert _train(out, "--resume") == 0
    assert parameter_digest(load_policy(out).policy) == digest
    assert main(["train", "robot2d", "--model", "abnet", "--heads", "3", "--epochs", "1",
                 "--out", str(out), "--resume", "--no-progress"]) == 2
    assert "resume with the same --model" in capsys.readouterr().err
    assert main(["train", "robot2d", "--model", "bnet", "--out", str(tmp_path / "none"),
                 "--resume", "--no-progress"]) == 2
    assert "no checkpoint.pt in" in capsys.readouterr().err
    assert main(["eval", "manipulator", "--checkpoint", str(out), "--runs", "2"]) == 2
    assert "is a 'robot2d' model, not 'manipulator'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "robot2d", "--model", "mlp", "--out", str(tmp_path)])


SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "robot2d"


def test_train_on_the_authors_mat_file(tmp_path):
    mat = SHARED / "dataM_valid.mat"
    if not mat.is_file():
        pytest.skip("authors' data not available")
    out = tmp_path / "mat"
    assert main(["train", "robot2d", "--model", "e2e", "--data", str(mat), "--epochs", "1",
                 "--out", str(out), "--no-progress"]) == 0
    meta = load_checkpoint(out)["metadata"]
    assert meta["data_source"] == str(mat) and meta["train_samples"] > 1000
    # Either file of the authors' pair tests on the same full-rate trajectory (merged).
    reports = []
    for name in ("dataM_train.mat", "dataM_valid.mat"):
        js = tmp_path / f"{name}.json"
        assert main(["eval", "robot2d", "--checkpoint", str(out), "--test-data",
                     str(SHARED / name), "--runs", "2", "--steps", "8", "--json", str(js)]) == 0
        reports.append(json.loads(js.read_text()))
    assert reports[0]["mse"] == reports[1]["mse"]
    assert reports[0]["test_trajectory"] == reports[1]["test_trajectory"]
    assert reports[1]["reference_step_error"] < 2e-3  # full rate, not every tenth row


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("torchrun", path=os.path.dirname(sys.executable)) is None,
                    reason="torchrun not installed")
def test_ddp_two_cpu_processes(tmp_path):
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    out = tmp_path / "ddp"
    cmd = [torchrun, "--standalone", "--nproc_per_node", "2", "-m", "abnet", "train",
           "robot2d", "--model", "abnet-sc", "--heads", "2", "--epochs", "1",
           "--trajectories", "2", "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["world_size"] == 2
    assert summary["ranks_agree"] is True  # all-gathered parameter digests are identical
    state = load_checkpoint(out)
    assert state["world_size"] == 2 and state["finalized"] and state["epoch"] == 1
    policy = load_policy(out).policy
    assert policy.net.lower == "shared"
    assert torch.isfinite(torch.cat([p.flatten() for p in policy.parameters()])).all()


def test_driving_train_eval_via_cli(tmp_path, capsys):
    pytest.importorskip("casadi")
    from abnet.data import generate_driving_dataset

    data = tmp_path / "data"
    generate_driving_dataset(data, episodes=2, steps=10, seed=0, workers=1)
    out = tmp_path / "att"
    assert main(["train", "driving", "--model", "abnet-att", "--heads", "2", "--data", str(data),
                 "--epochs", "1", "--batch-size", "2", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["model"] == "abnet-att" and summary["heads"] == 2 and summary["epochs"] == 1
    js = tmp_path / "att.json"
    assert main(["eval", "driving", "--checkpoint", str(out), "--runs", "3", "--steps", "6",
                 "--noise", "0.5", "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    for key in ("crash_rate", "pass_rate", "safety", "conservativeness_mean",
                "conservativeness_std", "u1_uncertainty", "u2_uncertainty"):
        assert isinstance(rep[key], float), key
    assert rep["runs"] == 3 and rep["noise"] == 0.5
    assert "PASS" in capsys.readouterr().out
    # a robot-only model name or robot-only option is refused with a message, not a traceback
    assert main(["train", "driving", "--model", "e2e", "--out", str(tmp_path / "x"),
                 "--data", str(data), "--no-progress"]) == 2
    assert main(["eval", "driving", "--checkpoint", str(out), "--test-data", "t.mat"]) == 2
    assert main(["train", "robot2d", "--model", "abnet-att", "--out", str(tmp_path / "y")]) == 2
    # a rerun into the same folder needs --resume (settings from the checkpoint) or --overwrite
    capsys.readouterr()
    again = ["train", "driving", "--model", "abnet-att", "--data", str(data), "--out", str(out),
             "--no-progress"]
    assert main(again) == 2
    assert "already holds a checkpoint" in capsys.readouterr().err
    assert main([*again, "--resume"]) == 0  # --heads, --epochs, --batch-size of the run
    assert json.loads((out / "train_summary.json").read_text())["epochs"] == 1
    assert main([*again, "--resume", "--lr", "0.01"]) == 2
    assert "lr (--lr) is 0.001 in the checkpoint, 0.01 in this run" in capsys.readouterr().err


def test_fresh_run_into_a_checkpoint_folder_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out) == 0
    digest = parameter_digest(load_policy(out).policy)
    capsys.readouterr()
    assert _train(out, "--seed", "3") == 2
    err = capsys.readouterr().err
    assert "already holds a checkpoint" in err and "--resume" in err and "--overwrite" in err
    assert parameter_digest(load_policy(out).policy) == digest  # not replaced
    assert _train(out, "--seed", "3", "--overwrite") == 0
    assert parameter_digest(load_policy(out).policy) != digest
    assert load_checkpoint(out)["train_config"]["seed"] == 3
    assert _train(out, "--resume", "--overwrite") == 2
    assert "exclude each other" in capsys.readouterr().err


def test_resume_refuses_other_data_lr_seed_batch_size(tmp_path, capsys):
    from abnet.envs import Robot2D
    from abnet.experts import generate_dataset

    data, other = tmp_path / "a.npz", tmp_path / "b.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=20, seed=0).save(data)
    generate_dataset(Robot2D(), n_trajectories=3, steps=20, seed=1).save(other)
    out = tmp_path / "run"
    base = ["train", "robot2d", "--model", "e2e", "--out", str(out), "--no-progress"]
    assert main([*base, "--data", str(data), "--epochs", "1", "--lr", "0.002"]) == 0
    before = load_checkpoint(out)
    capsys.readouterr()
    cases = [
        (["--data", str(other)], "training / validation data (--data, --valid) differ"),
        (["--data", str(data), "--lr", "0.01"], "lr (--lr) is 0.002 in the checkpoint, 0.01"),
        (["--data", str(data), "--seed", "5"], "seed (--seed) is 0 in the checkpoint, 5 in"),
        (["--data", str(data), "--batch-size", "7"], "batch_size (--batch-size) is 64 in the"),
    ]
    for extra, message in cases:
        assert main([*base, "--resume", *extra]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and "--overwrite" in err and err.count("\n") == 1, err
    after = load_checkpoint(out)
    assert after["metadata"]["data_source"] == str(data) == before["metadata"]["data_source"]
    assert after["train_config"] == before["train_config"]
    # options not given again keep the run's own: --lr 0.002 here; more epochs continue it
    assert main([*base, "--resume", "--data", str(data), "--epochs", "2"]) == 2  # finished
    assert "finished at epoch 1" in capsys.readouterr().err
    assert main([*base, "--resume", "--data", str(data)]) == 0
    assert main([*base, "--resume"]) == 0  # --data too: the file the run recorded
    assert load_checkpoint(out)["metadata"]["data_source"] == str(data)


def _wait_for(predicate, seconds=120.0):
    import time

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return False


def test_two_trains_into_one_out_and_the_lock_of_a_killed_run(tmp_path, capsys):
    import signal

    out = tmp_path / "run"
    lock = out / ".abnet.lock"
    cmd = [sys.executable, "-m", "abnet", "train", "robot2d", "--model", "e2e",
           "--trajectories", "2", "--epochs", "100000", "--out", str(out), "--no-progress"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        assert _wait_for(lambda: lock.is_file() and b"pid" in lock.read_bytes()), \
            "the first run never took the folder"
        assert first.poll() is None
        assert _train(out, "--overwrite") == 2  # the second writer is refused
        err = capsys.readouterr().err
        assert f"is in use by another abnet run (pid {first.pid}" in err
        assert err.count("\n") == 1
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
        first.stderr.close()
    assert lock.is_file()  # a killed run leaves its lock file ...
    (out / ".checkpoint.pt.killed_1.tmp").write_bytes(b"partial")  # ... and maybe a temp file
    assert _train(out, "--overwrite") == 0  # ... which blocks nobody
    assert not lock.exists() and not (out / ".checkpoint.pt.killed_1.tmp").exists()
    for name in ("checkpoint.pt", "train_summary.json", "data.npz"):
        assert oct(os.stat(out / name).st_mode & 0o777) == oct(0o666 & ~_umask()), name


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


class _RunsCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def test_malicious_checkpoint_never_runs_through_the_cli(tmp_path, capsys):
    marker = tmp_path / "ran"
    out = tmp_path / "run"
    assert _train(out) == 0
    state = load_checkpoint(out)
    state["metadata"] = {**state["metadata"], "note": _RunsCode(marker)}
    torch.save(state, out / "checkpoint.pt")
    torch.load(out / "checkpoint.pt", weights_only=False)
    assert marker.is_file()  # the file is live
    marker.unlink()
    capsys.readouterr()
    calls = [
        ["eval", "robot2d", "--checkpoint", str(out), "--runs", "1", "--steps", "2"],
        ["eval", "driving", "--checkpoint", str(out), "--runs", "1", "--steps", "2"],
        ["train", "robot2d", "--model", "abnet", "--heads", "2", "--epochs", "1",
         "--trajectories", "2", "--out", str(out), "--no-progress", "--resume"],
    ]
    for argv in calls:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "was not loaded (unpickling it could run code)" in err and str(out) in err
        assert err.count("\n") == 1
    assert not marker.exists()


def test_threads_explore_and_dagger_options(tmp_path, capsys):
    before = torch.get_num_threads()
    try:
        out = tmp_path / "dg"
        assert _train(out, "--threads", "1", "--explore", "0.2", "--dagger", "1") == 0
        assert torch.get_num_threads() == 1
        state = load_checkpoint(out)
        assert [r["round"] for r in state["metadata"]["dagger"]] == [1]
        from abnet.data import TrajectoryDataset

        assert TrajectoryDataset.load(out / "data.npz").metadata["explore"] == 0.2
    finally:
        torch.set_num_threads(before)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "robot2d", "--model", "bnet", "--out", str(tmp_path / "x"),
              "--explore", "-1"])
    assert exit_info.value.code == 2
    assert "expected a finite number >= 0, got -1" in capsys.readouterr().err


def test_fused_adam_option_is_recorded_and_kept_on_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "--fused-adam") == 0
    assert load_checkpoint(out)["plan"]["fused_adam"] is True
    digest = parameter_digest(load_policy(out).policy)
    # a resume without the flag continues the fused run (a finished one: nothing changes)
    assert _train(out, "--resume") == 0
    assert parameter_digest(load_policy(out).policy) == digest
    capsys.readouterr()
    assert main(["train", "driving", "--model", "bnet", "--out", str(tmp_path / "d"),
                 "--fused-adam", "--no-progress"]) == 2
    assert "--fused-adam is for the robot tasks" in capsys.readouterr().err


def test_train_noise_flags_reach_train_and_the_checkpoint(tmp_path, capsys):
    out = tmp_path / "na"
    assert _train(out, "--train-noise", "0.1", "--train-noise-mode", "gaussian",
                  "--train-noise-shared") == 0
    recorded = load_checkpoint(out)["metadata"]["train_noise"]
    assert "gaussian" in json.dumps(recorded) and "0.1" in json.dumps(recorded)
    clean = tmp_path / "clean"
    assert _train(clean) == 0
    assert "train_noise" not in load_checkpoint(clean)["metadata"]
    # the noisy run trained on other inputs: other parameters from the same seed
    assert parameter_digest(load_policy(out).policy) != parameter_digest(load_policy(clean).policy)
    capsys.readouterr()
    assert _train(tmp_path / "x", "--train-noise-shared") == 2
    assert "need --train-noise LEVEL" in capsys.readouterr().err
    assert main(["train", "driving", "--model", "bnet", "--out", str(tmp_path / "d"),
                 "--train-noise", "0.1", "--no-progress"]) == 2
    assert "--train-noise: for the robot" in capsys.readouterr().err
