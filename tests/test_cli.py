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
                 "--noise-mode", "gaussian", "--shared-noise", "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert rep["noise_mode"] == "gaussian" and rep["shared_noise"] is True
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
