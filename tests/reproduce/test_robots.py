import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from abnet.envs import Robot2D
from abnet.experts import generate_dataset
from abnet.reproduce import reproduce
from abnet.reproduce._robots import format_table
from abnet.tasks import StressTest, plan_for
from abnet.train import load_checkpoint, load_policy, read_metrics
from abnet.train._loop import parameter_digest


def test_reproduce_subset_then_rerun_skips(tmp_path, capsys):
    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=137, seed=0).save(data)
    out = tmp_path / "repro"
    kw = dict(quick=True, data=data, out=out, epochs=1, runs=3, models=["BNet", "ABNet-10-sc"])
    summary = reproduce("robot2d", **kw)
    assert set(summary["results"]) == {"BNet", "ABNet-10-sc"}
    saved = json.loads((out / "results.json").read_text())
    assert saved["results"]["BNet"]["runs"] == 3
    assert saved["paper"]["BNet"]["safety"] == pytest.approx(5.045)
    for label, r in saved["results"].items():
        folder = out / "models" / label.lower()
        # the times are the checkpoint's epoch times and include the simulation's own time
        history = load_checkpoint(folder / "checkpoint.pt")["history"]
        assert r["train_seconds"] == pytest.approx(sum(h["seconds"] for h in history))
        # each model's folder holds its training log: one row per epoch of that history
        rows = read_metrics(folder)
        assert [(m["epoch"], m["train_loss"], m["val_loss"]) for m in rows] == [
            (h["epoch"], h["train_loss"], h["val_loss"]) for h in history]
        assert (folder / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert r["eval_seconds"] >= r["seconds"] > 0
        # SAFETY, CONSER. and crash rate recomputed from the saved rollout (steps and sub-steps)
        roll = np.load(folder / "rollout.npz")
        run_min = np.minimum(roll["barrier"].min(axis=(0, 2)),
                             roll["substep_barrier"].min(axis=(0, 2)))
        assert run_min.shape == (3,)
        assert r["safety"] == pytest.approx(run_min.min(), rel=1e-12)
        assert r["conservativeness_mean"] == pytest.approx(run_min.mean(), rel=1e-12)
        assert r["crash_rate"] == pytest.approx((run_min < 0).mean())
    assert [p["heads"] for p in saved["scalable"]] == [1, 2, 5, 10]
    names = sorted(p.split("/")[-1] for p in saved["figures"])
    assert names == ["barrier.png", "controls.png", "scalable.png", "stress.png",
                     "trajectories.png"]
    err = capsys.readouterr()
    assert "reduced from the paper's setting" in err.err
    assert "| BNet |" in err.out and "[5.045]" in err.out
    # second run: nothing is trained or evaluated again
    again = reproduce("robot2d", **kw)
    err = capsys.readouterr().err
    # two models, the scalable curve and the two models' stress tests
    assert err.count("done earlier, skipped") == 5
    assert again["results"]["BNet"]["mse"] == summary["results"]["BNet"]["mse"]
    with pytest.raises(ValueError, match=r"unknown model label\(s\) \['ABNet-7'\]"):
        reproduce("robot2d", **{**kw, "models": ["ABNet-7"]})


def test_the_stress_test_is_a_second_table_with_its_own_runs(tmp_path, capsys):
    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(data)
    stress = StressTest("obstacle radius 6 -> 7", env={"obstacles": ((40.0, 15.0, 7.0),)},
                        noise=0.2)
    plan = replace(plan_for("robot2d", True), stress=stress)
    out = tmp_path / "run"
    kw = dict(plan=plan, data=data, out=out, epochs=1, runs=3, models=["E2E", "DFB"],
              workers=1)
    summary = reproduce("robot2d", **kw)
    printed = capsys.readouterr().out
    first, second = printed.index("Table 1 (robot2d)"), printed.index("Stress test (robot2d)")
    assert first < second
    assert ("Stress test (robot2d): obstacle radius 6 -> 7; input noise 20% uniform, one draw "
            "per step for the whole model, 3 runs.") in printed
    assert ("Table 1 (robot2d): ours [paper]; input noise 10% uniform, one draw per step for "
            "the whole model, 3 runs") in printed
    table_md = (out / "table.md").read_text()
    assert "Table 1 (robot2d)" in table_md and "obstacle radius 6 -> 7" in table_md
    saved = json.loads((out / "results.json").read_text())
    assert saved["stress"] == json.loads(json.dumps(summary["stress"]))
    assert saved["stress"]["name"] == "obstacle radius 6 -> 7"
    assert saved["stress"]["env"]["obstacles"] == [[40.0, 15.0, 7.0]]
    # the runs start where the nominal test's do, toward its destination
    nominal = saved["results"]["E2E"]
    assert saved["stress"]["reference"]["goal"] == nominal["test_goal"]
    assert saved["stress"]["reference"]["steps"] == nominal["steps"]
    for label, r in saved["stress"]["results"].items():
        assert r["runs"] == 3 and r["noise"] == 0.2 and r["seed"] == 0
        assert (r["steps"], r["run_steps"]) == (nominal["steps"], nominal["run_steps"])
        assert r["certified_model"] == (label == "DFB")
        line = [ln for ln in table_md.splitlines() if ln.startswith(f"| {label} |")][-1]
        assert line.count("|") == 11 and f"| {r['crash_rate']:.0%} |" in line
        # b of the radius-7 obstacle along the saved runs, and the metrics from them
        roll = np.load(out / "models" / label.lower() / "stress_rollout.npz")
        p = roll["states"][..., :2]
        b = ((p - np.array([40.0, 15.0])) ** 2).sum(-1) - 49.0
        np.testing.assert_allclose(roll["barrier"][..., 0], b, rtol=1e-12, atol=1e-9)
        run_min = np.minimum(b.min(0), roll["substep_barrier"].min(axis=(0, 2)))
        assert r["safety"] == pytest.approx(run_min.min(), rel=1e-12)
        assert r["crash_rate"] == pytest.approx((run_min < 0).mean())
    # DFB's filter read the radius-7 obstacle: no crash (E2E has no filter)
    assert saved["stress"]["results"]["DFB"]["crash_rate"] == 0.0
    assert any(f.endswith("stress.png") for f in saved["figures"])
    # a rerun reuses the stress entries; another setting tests again
    reproduce("robot2d", **kw)
    assert capsys.readouterr().err.count("done earlier, skipped") == 4
    other = replace(stress, name="noise 30%", env={}, noise=0.3)
    again = reproduce("robot2d", **{**kw, "plan": replace(plan, stress=other)})
    assert capsys.readouterr().err.count("done earlier, skipped") == 2
    assert again["stress"]["env"]["obstacles"] == [[40.0, 15.0, 6.0]]
    assert all(r["noise"] == 0.3 for r in again["stress"]["results"].values())
    two = replace(stress, env={"obstacles": ((40.0, 15.0, 7.0), (20.0, 30.0, 2.0))})
    with pytest.raises(ValueError, match=r"plan.stress.env must keep the environment's 1 "):
        reproduce("robot2d", **{**kw, "plan": replace(plan, stress=two)})
    # no stress test in the plan: no second table
    none = reproduce("robot2d", **{**kw, "plan": replace(plan, stress=None)})
    assert none["stress"] is None and "Stress test" not in capsys.readouterr().out


def test_the_noise_process_is_in_the_tests_cache_key_not_the_trainings(tmp_path, capsys):
    """Per-member draws after a shared run: the table, the scalable curve and the stress test
    are tested again (their entries say so), the model is not trained again; a rerun of
    either process is served by the cache."""
    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(data)
    out = tmp_path / "run"
    kw = dict(quick=True, data=data, out=out, epochs=1, runs=3, models=["ABNet-10-sc"],
              workers=1)
    shared = reproduce("robot2d", **kw)
    folder = out / "models" / "abnet-10-sc"
    trained = (folder / "checkpoint.pt").read_bytes(), (folder / "plan.json").read_text()
    assert "noise_draws" not in json.loads(trained[1])  # (the training's key)
    capsys.readouterr()
    per = reproduce("robot2d", **kw, noise_draws="per-member")
    err = capsys.readouterr()
    assert "done earlier, skipped" not in err.err and "training 1 model" not in err.err
    assert (folder / "checkpoint.pt").read_bytes() == trained[0]
    assert (folder / "plan.json").read_text() == trained[1]
    a, b = shared["results"]["ABNet-10-sc"], per["results"]["ABNet-10-sc"]
    assert (a["shared_noise"], b["shared_noise"]) == (True, False)
    assert a["plan"]["noise_draws"] == "shared" and b["plan"]["noise_draws"] == "per-member"
    assert a["u1_uncertainty"] != b["u1_uncertainty"]  # ten heads: other inputs
    assert shared["scalable"][-1]["u1_uncertainty"] == a["u1_uncertainty"]
    assert per["scalable"][-1]["u1_uncertainty"] == b["u1_uncertainty"]
    assert per["stress"]["results"]["ABNet-10-sc"]["shared_noise"] is False
    assert per["noise_process"] == "one draw per member"
    assert json.loads((out / "results.json").read_text())["plan"]["noise_draws"] == "per-member"
    table = (out / "table.md").read_text()
    assert ("Table 1 (robot2d): ours [paper]; input noise 10% uniform, one draw per member, "
            "3 runs") in table
    assert "Stress test (robot2d): obstacle radius 6 -> 8; input noise 10% uniform, one draw " \
           "per member, 3 runs." in table
    reproduce("robot2d", **kw, noise_draws="per-member")
    assert capsys.readouterr().err.count("done earlier, skipped") == 3  # table, curve, stress
    with pytest.raises(ValueError, match="noise_draws must be 'shared'"):
        reproduce("robot2d", **kw, noise_draws="per member")


def test_format_table_layout():
    row = {"mse": 0.01, "mse_std": 0.002, "safety": 3.0, "conservativeness_mean": 4.0,
           "conservativeness_std": 0.5, "u1_uncertainty": 0.05, "u2_uncertainty": 0.02,
           "crash_rate": 0.0, "goal_rate": 1.0, "certified_model": True,
           "train_seconds": 12.0, "eval_seconds": 3.0}
    text = format_table("manipulator", {"ABNet-100": row})
    assert text.startswith("Table 2 (manipulator)")
    line = [ln for ln in text.splitlines() if ln.startswith("| ABNet-100")][0]
    assert "0.0100 ± 0.0020 [1.1e-04 ± 4.4e-05]" in line and "| yes |" in line


def _mode(path):
    import os

    return os.stat(path).st_mode & 0o777


def test_reproduce_cache_survives_moves_and_recomputes_corrupt_entries(tmp_path, monkeypatch,
                                                                       capsys):
    import os
    import shutil

    import torch

    first = tmp_path / "first"
    first.mkdir()
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(first / "train.npz")
    kw = dict(quick=True, epochs=1, runs=2, models=["BNet"])
    monkeypatch.chdir(first)
    reproduce("robot2d", data="train.npz", out="repro", **kw)  # relative paths
    folder = first / "repro" / "models" / "bnet"
    for name in ("eval.json", "plan.json", "rollout.npz", "checkpoint.pt"):
        assert _mode(folder / name) == 0o666 & ~_umask(), name
    assert _mode(first / "repro" / "results.json") == 0o666 & ~_umask()
    capsys.readouterr()

    # the same data and folder, moved, from another working directory: nothing is redone
    moved = tmp_path / "moved"
    shutil.move(first, moved)
    monkeypatch.chdir(tmp_path)
    out, data = moved / "repro", moved / "train.npz"
    folder = out / "models" / "bnet"
    stamp = os.stat(folder / "checkpoint.pt").st_mtime_ns
    reproduce("robot2d", data=data, out=out, **kw)
    assert "[1/1] BNet: done earlier, skipped" in capsys.readouterr().err
    assert os.stat(folder / "checkpoint.pt").st_mtime_ns == stamp

    # a truncated eval.json is named and re-evaluated (the finished model is kept);
    # temporary files of killed writes are removed
    text = (folder / "eval.json").read_text()
    (folder / "eval.json").write_text(text[: len(text) // 2])
    for name in (".checkpoint.pt.abcd1234.tmp", ".eval.json.zzzz_999.tmp"):
        (folder / name).write_bytes(b"partial")
    again = reproduce("robot2d", data=data, out=out, **kw)
    err = capsys.readouterr().err
    assert f"the cached file {folder / 'eval.json'} is corrupt" in err
    assert "done earlier" not in err
    assert os.stat(folder / "checkpoint.pt").st_mtime_ns == stamp
    assert json.loads((folder / "eval.json").read_text())["mse"] == again["results"]["BNet"]["mse"]
    assert not [p for p in os.listdir(folder) if p.endswith(".tmp")]

    # a checkpoint that would run code when unpickled is refused, named, and retrained
    marker = tmp_path / "ran"
    torch.save({"format": "abnet-checkpoint-v1", "x": _RunsCode(marker)}, folder / "checkpoint.pt")
    (folder / "plan.json").write_text("{")  # and a truncated plan
    (folder / "eval.json").unlink()
    reproduce("robot2d", data=data, out=out, **kw)
    err = capsys.readouterr().err
    assert f"the cached file {folder / 'plan.json'} is corrupt" in err
    assert f"cannot load the checkpoint {folder / 'checkpoint.pt'}" in err
    assert "was not loaded" in err and "training it again" in err
    assert not marker.exists()
    assert load_checkpoint(folder)["finalized"]
    # another data file (other content) retrains
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=5).save(data)
    stamp = os.stat(folder / "checkpoint.pt").st_mtime_ns
    reproduce("robot2d", data=data, out=out, **kw)
    assert "done earlier" not in capsys.readouterr().err
    assert os.stat(folder / "checkpoint.pt").st_mtime_ns != stamp


def test_reproduce_retrains_a_checkpoint_of_an_earlier_format(tmp_path, capsys):
    from abnet.checkpoint import FORMAT
    from abnet.train import save_checkpoint

    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(data)
    kw = dict(quick=True, epochs=1, runs=2, models=["BNet"], data=data, out=tmp_path / "r")
    reproduce("robot2d", **kw)
    folder = tmp_path / "r" / "models" / "bnet"
    state = load_checkpoint(folder)
    save_checkpoint({**state, "format": "abnet-checkpoint-v1"}, folder / "checkpoint.pt")
    (folder / "eval.json").unlink()
    capsys.readouterr()
    reproduce("robot2d", **kw)
    err = capsys.readouterr().err
    assert "was written by an earlier abnet (format 'abnet-checkpoint-v1')" in err
    assert load_checkpoint(folder)["format"] == FORMAT
    with pytest.raises(ValueError, match="written by an earlier abnet"):
        save_checkpoint({**state, "format": "abnet-checkpoint-v1"}, folder / "checkpoint.pt")
        load_policy(folder)


class _RunsCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def _umask():
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_cache_entries_keyed_by_the_typed_path_still_match():
    from abnet.reproduce._robots import _same_plan

    want = {"epochs": 1, "data": {"sha256": "ab12"}}
    assert _same_plan({"epochs": 1, "data": "runs/x/data.npz"}, want, "runs/x/data.npz")
    assert _same_plan({"epochs": 1, "data": {"sha256": "ab12"}}, want, "elsewhere.npz")
    assert not _same_plan({"epochs": 1, "data": "other.npz"}, want, "runs/x/data.npz")
    assert not _same_plan({"epochs": 2, "data": "runs/x/data.npz"}, want, "runs/x/data.npz")
    assert not _same_plan({"epochs": 1, "data": {"sha256": "cd34"}}, want, "runs/x/data.npz")
    assert not _same_plan(None, want, "runs/x/data.npz")


def test_driving_eval_cache_recomputes_corrupt_entries(tmp_path, capsys):
    import torch

    from abnet.eval._driving import DrivingEvalResult
    from abnet.reproduce._driving import _eval_cached

    calls = []

    def run():
        calls.append(1)
        return DrivingEvalResult({"crash_rate": 0.0, "seconds": 1.0}, torch.zeros(3, 2, 5),
                                 torch.zeros(2, 2, 2), torch.zeros(2, 2), torch.zeros(2, 2),
                                 None)

    key = {"runs": 2, "parameters": "abc"}
    first, _ = _eval_cached(tmp_path, run, key, "noise0.5", record=False)
    again, roll = _eval_cached(tmp_path, run, key, "noise0.5", record=False)
    assert len(calls) == 1 and again == first and roll["states"].shape == (3, 2, 5)
    metrics = tmp_path / "eval_noise0.5.json"
    assert _mode(metrics) == _mode(tmp_path / "rollout_noise0.5.npz") == 0o666 & ~_umask()
    metrics.write_text(metrics.read_text()[:10])
    _eval_cached(tmp_path, run, key, "noise0.5", record=False)
    assert len(calls) == 2
    assert f"the cached file {metrics} is corrupt" in capsys.readouterr().err
    rollout = tmp_path / "rollout_noise0.5.npz"
    rollout.write_bytes(rollout.read_bytes()[:40])
    _eval_cached(tmp_path, run, key, "noise0.5", record=False)
    assert len(calls) == 3
    assert f"the cached rollout {rollout} is unreadable" in capsys.readouterr().err


def test_training_in_worker_processes_gives_the_same_models_and_table(tmp_path):
    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(data)
    kw = dict(quick=True, data=data, epochs=1, runs=2, models=["E2E", "BNet"])
    one = reproduce("robot2d", out=tmp_path / "one", workers=1, **kw)
    two = reproduce("robot2d", out=tmp_path / "two", workers=2, **kw)
    for label in ("E2E", "BNet"):
        digests = [parameter_digest(load_policy(tmp_path / run / "models" / label.lower()).policy)
                   for run in ("one", "two")]
        assert digests[0] == digests[1]
        for key in ("mse", "safety", "crash_rate", "u1_uncertainty"):
            assert one["results"][label][key] == two["results"][label][key]
    with pytest.raises(ValueError, match="workers must be a positive int"):
        reproduce("robot2d", out=tmp_path / "bad", workers=0, **kw)


def test_a_plans_solo_models_train_first_alone_and_its_kernel_is_recorded(tmp_path, capsys):
    data = tmp_path / "train.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(data)
    plan = replace(plan_for("robot2d", True), solo=("BNet",), fused_adam=True)
    kw = dict(plan=plan, data=data, epochs=1, runs=2, models=["E2E", "BNet", "DFB"])
    summary = reproduce("robot2d", out=tmp_path / "run", workers=2, **kw)
    err = capsys.readouterr().err
    threads = 2 * torch.get_num_threads()  # (the workers' threads: 2 x this process's)
    assert (f"training 3 model(s), first BNet alone on {threads} threads, in 2 worker "
            "processes") in err, err
    assert not any("solo" in n or "fused" in n for n in summary["reductions"])
    for label in ("E2E", "BNet", "DFB"):
        folder = tmp_path / "run" / "models" / label.lower()
        assert json.loads((folder / "plan.json").read_text())["fused_adam"] is True
        assert load_checkpoint(folder)["plan"]["fused_adam"] is True
    # the same folder without the option is another plan: every model trains again
    reproduce("robot2d", out=tmp_path / "run", workers=1,
              **{**kw, "plan": replace(plan, fused_adam=False)})
    assert capsys.readouterr().err.count("trained in") == 3
    assert "fused_adam" not in load_checkpoint(tmp_path / "run" / "models" / "bnet")["plan"]


def test_cache_entries_of_the_wrong_schema_are_dropped_and_recomputed(tmp_path, capsys):
    generate_dataset(Robot2D(), n_trajectories=3, steps=60, seed=0).save(tmp_path / "train.npz")
    out = tmp_path / "repro"
    kw = dict(quick=True, data=tmp_path / "train.npz", out=out, epochs=1, runs=2,
              models=["BNet"])
    first = reproduce("robot2d", **kw)["results"]["BNet"]
    folder = out / "models" / "bnet"
    stamp = (folder / "checkpoint.pt").stat().st_mtime_ns
    capsys.readouterr()

    def rerun(expected):
        again = reproduce("robot2d", **kw)["results"]["BNet"]
        err = capsys.readouterr().err
        assert expected in err, err
        assert "[1/1] BNet: done earlier" not in err
        saved = json.loads((folder / "eval.json").read_text())
        assert isinstance(saved["mse"], float) and isinstance(saved["safety"], float)
        assert saved["mse"] == again["mse"] == pytest.approx(first["mse"], rel=1e-9)
        assert (folder / "checkpoint.pt").stat().st_mtime_ns == stamp  # not retrained
        return err

    entry = json.loads((folder / "eval.json").read_text())
    (folder / "eval.json").write_text(json.dumps({**entry, "mse": "0.1"}))
    rerun(f"the cached file {folder / 'eval.json'} is dropped: its 'mse' is '0.1', not a number")
    entry = json.loads((folder / "eval.json").read_text())
    del entry["safety"]
    (folder / "eval.json").write_text(json.dumps(entry))
    rerun(f"the cached file {folder / 'eval.json'} is dropped: it has no 'safety'")
    entry = json.loads((folder / "eval.json").read_text())
    (folder / "eval.json").write_text(json.dumps({**entry, "runs": 5}))
    rerun("its 'runs' is 5, the plan's is 2")

    roll = dict(np.load(folder / "rollout.npz"))
    np.savez(folder / "rollout.npz", **{**roll, "states": roll["states"][:, :1]})
    rerun(f"the cached rollout {folder / 'rollout.npz'} is dropped: its 'states' has shape")
    roll = dict(np.load(folder / "rollout.npz"))
    np.savez(folder / "rollout.npz", **{k: v for k, v in roll.items() if k != "barrier"})
    rerun("is dropped: it has no array 'barrier'")
    (folder / "rollout.npz").write_bytes((folder / "rollout.npz").read_bytes()[:100])
    rerun(f"the cached rollout {folder / 'rollout.npz'} is unreadable")

    # the stress test's entry and the scalable curve are checked the same way
    stress = folder / "stress.json"
    (stress).write_text(json.dumps({**json.loads(stress.read_text()), "crash_rate": None}))
    reproduce("robot2d", **kw)
    err = capsys.readouterr().err
    assert f"the cached file {stress} is dropped: its 'crash_rate' is None" in err
    assert isinstance(json.loads(stress.read_text())["crash_rate"], float)


def test_driving_eval_cache_recomputes_entries_of_the_wrong_schema(tmp_path, capsys):
    import torch

    from abnet.eval._driving import DrivingEvalResult
    from abnet.reproduce._driving import _eval_cached

    calls = []

    def run():
        calls.append(1)
        return DrivingEvalResult({"crash_rate": 0.5, "safety": -1.0, "seconds": 1.0},
                                 torch.zeros(4, 2, 5), torch.zeros(3, 2, 2), torch.zeros(3, 2),
                                 torch.zeros(2, 2), None)

    key = {"runs": 2, "parameters": "abc"}
    metrics, rollout = tmp_path / "eval_noise0.json", tmp_path / "rollout_noise0.npz"
    _eval_cached(tmp_path, run, key, "noise0", record=False)
    good = json.loads(metrics.read_text())
    cases = [
        (lambda: metrics.write_text(json.dumps({**good, "crash_rate": "0.5"})),
         f"the cached file {metrics} is dropped: its 'crash_rate' is '0.5', not a number"),
        (lambda: metrics.write_text(json.dumps({k: v for k, v in good.items()
                                                if k != "crash_rate"})),
         "it has no 'crash_rate'"),
        (lambda: metrics.write_text(json.dumps({**good, "safety": [1]})),
         "its 'safety' is [1], not a number or null"),
        (lambda: np.savez(rollout, states=np.zeros((4, 3, 5)), controls=np.zeros((3, 3, 2)),
                          obstacle=np.zeros((3, 2))),
         f"the cached rollout {rollout} is dropped: its 'states' has shape (4, 3, 5)"),
        (lambda: np.savez(rollout, states=np.zeros((4, 2, 5)), controls=np.zeros((4, 2, 2)),
                          obstacle=np.zeros((2, 2))),
         "its 'controls' has shape (4, 2, 2), expected 3 along axis 0"),
        (lambda: np.savez(rollout, states=np.zeros((4, 2, 5)), obstacle=np.zeros((2, 2))),
         "it has no array 'controls'"),
    ]
    for n, (corrupt, message) in enumerate(cases, start=2):
        corrupt()
        saved, roll = _eval_cached(tmp_path, run, key, "noise0", record=False)
        assert len(calls) == n, message
        assert message in capsys.readouterr().err
        assert saved == good and roll["controls"].shape == (3, 2, 2)
    _eval_cached(tmp_path, run, key, "noise0", record=False)  # healed: read from the cache
    assert len(calls) == len(cases) + 1 and capsys.readouterr().err == ""
