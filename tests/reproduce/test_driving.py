"""``abnet reproduce driving``: plans, Fig. 9 control profiles, attention bands, figure files."""

import json

import numpy as np
import pytest
import torch

from abnet.checkpoint import load_checkpoint, load_driving_model
from abnet.envs.driving import Camera
from abnet.eval._metrics import control_uncertainty
from abnet.reproduce import reproduce
from abnet.reproduce._driving import attention_columns, control_profiles, controls_figure
from abnet.tasks import DrivingPlan
from abnet.train._driving import held_out_r2


def test_control_profiles_are_mean_and_std_over_runs():
    gen = np.random.default_rng(0)
    controls = gen.normal(size=(6, 5, 2))
    controls[3, 2, 1] = np.nan  # run 2 diverged: left out of the profile
    t, mean, std = control_profiles(controls, 0.1)
    kept = controls[:, [0, 1, 3, 4]]
    np.testing.assert_allclose(t, 0.1 * np.arange(6))
    np.testing.assert_allclose(mean, kept.mean(axis=1))
    np.testing.assert_allclose(std, kept.std(axis=1))
    # the band's mean over time is the u_i UNCERTAINTY of the table
    unc = control_uncertainty(torch.from_numpy(kept)).numpy()
    np.testing.assert_allclose(std.mean(axis=0), unc)
    _, mean0, std0 = control_profiles(np.full((3, 2, 2), np.nan), 0.1)
    assert np.isnan(mean0).all() and np.isnan(std0).all()
    with pytest.raises(ValueError, match=r"controls must have shape \(T, N, 2\), got \(4, 2\)"):
        control_profiles(np.zeros((4, 2)), 0.1)
    with pytest.raises(ValueError, match="dt must be a positive number, got 0"):
        control_profiles(controls, 0)


def test_controls_figure_band_is_mean_plus_minus_std():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gen = np.random.default_rng(1)
    rollouts = {"BNet": {"controls": gen.normal(size=(7, 9, 2))},
                "ABNet": {"controls": 0.1 * gen.normal(size=(7, 9, 2))}}
    fig = controls_figure(rollouts, 0.1)
    try:
        for i, ax in enumerate(fig.axes[:2]):
            assert [line.get_label() for line in ax.lines] == ["BNet", "ABNet"]
            assert len(ax.collections) == 2
            for line, band, roll in zip(ax.lines, ax.collections, rollouts.values(),
                                        strict=True):
                u = roll["controls"][..., i]
                np.testing.assert_allclose(line.get_ydata(), u.mean(1))
                verts = band.get_paths()[0].vertices
                for k, tk in enumerate(0.1 * np.arange(7)):
                    ys = verts[np.isclose(verts[:, 0], tk), 1]
                    assert ys.min() == pytest.approx(u[k].mean() - u[k].std())
                    assert ys.max() == pytest.approx(u[k].mean() + u[k].std())
                # the band has the colour of its model's line
                np.testing.assert_allclose(band.get_facecolor()[0][:3],
                                           matplotlib.colors.to_rgb(line.get_color()))
    finally:
        plt.close(fig)


def test_attention_columns_lay_the_regions_out_left_to_right():
    camera = Camera()
    bands = {name: (first, stop) for name, first, stop in
             attention_columns(("full", "left_most", "left_lane", "centre", "right_lane",
                                "right_most", "centre"), camera)}
    assert list(bands) == ["full", "left_most", "left_lane", "centre", "right_lane",
                           "right_most"]
    assert bands["full"] == (0, camera.width)
    centre = camera.width // 2
    assert bands["centre"][0] < centre < bands["centre"][1]
    # image left is the road's left: the bands run left to right in this order
    assert bands["left_most"][0] == 0 and bands["right_most"][1] == camera.width
    firsts = [bands[n][0] for n in ("left_lane", "centre", "right_lane")]
    assert firsts == sorted(firsts) and len(set(firsts)) == 3
    with pytest.raises(ValueError, match="regions must be among"):
        attention_columns(("middle",))


@pytest.mark.parametrize(("trunk", "workers"), [("per_head", 1), ("shared", 2)])
def test_reproduce_small_plan_writes_tables_and_figures(driving_episodes, tmp_path, capsys,
                                                        trunk, workers):
    options = {k: {"trunk": trunk} for k in ("bnet", "abnet", "abnet-att")}
    plan = DrivingPlan(episodes=2, steps=12, epochs=1, seq_len=6, batch_size=2, runs=3,
                       eval_steps=4, members={"abnet": 2, "abnet-att": 2, "abnet-sc": 4},
                       curve_heads=(1, 2, 4), options=options, spread=(2, 2))
    out = tmp_path / "repro"
    summary = reproduce("driving", out=out, data=driving_episodes, plan=plan, workers=workers,
                                models=["bnet", "abnet", "abnet-att", "abnet-sc"])
    for kind in ("bnet", "abnet", "abnet-att", "abnet-sc"):
        assert (out / "models" / kind / "checkpoint.pt").is_file()
    assert load_driving_model(out / "models" / "abnet-sc")[0].config.trunk == trunk
    names = sorted(p.split("/")[-1] for p in summary["figures"])
    assert names == ["attention.png", "attention_bands.png", "closed_loop_abnet-sc.gif",
                     "controls.png", "head_scaling.png", "sample_frames.png",
                     "trajectories.png"]
    for p in summary["figures"]:
        assert (out / "figures" / p.split("/")[-1]).stat().st_size > 0
    assert [p["heads"] for p in summary["head_scaling"]] == [1, 2, 4]
    saved = json.loads((out / "results.json").read_text())
    # the whole model's point is Table 4's ABNet-sc run (one evaluation, not two)
    whole, row = saved["head_scaling"][-1], saved["tables"]["table4"]["ABNet-sc"]
    assert all(whole[k] == row[k] for k in whole if k != "heads")
    assert not (out / "models" / "abnet-sc" / "curve" / "heads4").exists()
    assert (out / "models" / "abnet-sc" / "curve" / "heads2" / "eval_noise0.5.json").is_file()
    assert saved["plan"]["runs"] == 3 and saved["plan"]["seq_len"] == 6
    table = (out / "tables.md").read_text()
    assert table.startswith("### Table 3 (image noise 0)")
    assert "### Table 4 (image noise 0.5, one draw per step for the whole model)" in table
    assert saved["noise_process"] == "one draw per step for the whole model"
    assert "| model | CRASH | PASS | SAFETY | CONSER. | u1 UNC. | u2 UNC. |" in table
    assert sum(line.startswith("| ABNet") for line in table.splitlines()) == 9
    # each model's held-out R² of its targets, on the validation episodes of its training
    assert "### Held-out R² of the targets" in table
    assert sorted(saved["target_r2"]) == ["ABNet", "ABNet-att", "ABNet-sc", "BNet"]
    val = load_checkpoint(out / "models" / "bnet")["metadata"]["val_episodes"]
    again = held_out_r2(load_driving_model(out / "models" / "abnet-sc")[0], driving_episodes,
                        val)
    assert saved["target_r2"]["ABNet-sc"] == pytest.approx(again, rel=1e-6)
    # the controls figure's band is the spread of the saved runs, whose mean over t is the
    # table's u_i UNCERTAINTY
    roll = np.load(out / "models" / "abnet" / "rollout_noise0.npz")
    assert roll["controls"].shape == (4, 3, 2) and roll["frames"].shape[0] == 4
    _, _, std = control_profiles(roll["controls"], 0.1)
    m = saved["tables"]["table3"]["ABNet"]
    assert std.mean(0) == pytest.approx([m["u1_uncertainty"], m["u2_uncertainty"]], rel=1e-5)
    assert "ABNet noise 0.5" in capsys.readouterr().err


def test_worker_processes_reproduce_the_single_process_tables(driving_episodes, tmp_path):
    """Training and evaluation jobs in two worker processes give the tables of one process
    (every job is seeded by itself), and the evaluation cache serves a rerun."""
    plan = DrivingPlan(episodes=2, steps=12, epochs=1, seq_len=6, batch_size=2, runs=2,
                       eval_steps=3, curve_heads=(), spread=(1, 2))
    kinds = ["v-e2e", "bnet"]
    one = reproduce("driving", out=tmp_path / "one", data=driving_episodes, plan=plan,
                            models=kinds, workers=1)
    two = reproduce("driving", out=tmp_path / "two", data=driving_episodes, plan=plan,
                            models=kinds, workers=2)
    for table in ("table3", "table4"):
        for label in ("V-E2E", "BNet"):
            a, b = one["tables"][table][label], two["tables"][table][label]
            assert {k: v for k, v in a.items() if k != "seconds"} == {
                k: v for k, v in b.items() if k != "seconds"}
    again = reproduce("driving", out=tmp_path / "two", data=driving_episodes, plan=plan,
                              models=kinds, workers=2)
    assert again["tables"]["table3"]["BNet"]["seconds"] == two["tables"]["table3"]["BNet"][
        "seconds"]  # read from the cache, not run again


def test_the_noise_process_and_the_noise_spread_are_tested_and_cached(driving_episodes,
                                                                      tmp_path, capsys):
    """Every row gets the plan's noise process; another process tests the models again at
    Table 4's noise (the spread test too), not at Table 3's noise 0, and trains nothing; the
    spread columns are abnet.eval.noise_spread of the saved copies of each scenario."""
    plan = DrivingPlan(episodes=2, steps=12, epochs=1, seq_len=6, batch_size=2, runs=2,
                       eval_steps=3, curve_heads=(), members={"e2e-dr": 2}, spread=(2, 3))
    kw = dict(out=tmp_path / "run", data=driving_episodes, models=["v-e2e", "e2e-dr"],
              workers=1)
    shared = reproduce("driving", plan=plan, **kw)
    ckpt = tmp_path / "run" / "models" / "e2e-dr" / "checkpoint.pt"
    trained = ckpt.read_bytes(), ckpt.stat().st_mtime_ns
    row = shared["tables"]["table4"]["E2Es-DR"]
    assert row["noise_draws"] == 1 and row["shared_noise"] is True
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    assert saved["plan"]["noise_draws"] == "shared" and saved["plan"]["spread"] == [2, 3]
    assert saved["noise_spread"] == {"scenarios": 2, "repeats": 3, "noise": 0.5, "seed": 1}
    folder = tmp_path / "run" / "models" / "e2e-dr"
    spread = json.loads((folder / "eval_spread_noise0.5.json").read_text())
    assert spread["runs"] == 6 and spread["repeats"] == 3 and spread["shared_noise"] is True
    controls = np.load(folder / "rollout_spread_noise0.5.npz")["controls"]  # (T, 6, 2)
    controls = controls.astype(np.float64)  # (float32 runs: the library sums in float32)
    expected = [np.mean([np.std(controls[t, g * 3:(g + 1) * 3, i]) for t in range(3)
                         for g in range(2)]) for i in range(2)]
    assert [row["u1_noise_spread"], row["u2_noise_spread"]] == pytest.approx(
        expected, rel=1e-4, abs=1e-10)
    assert max(expected) > 0  # the copies differ in their noise
    assert saved["tables"]["table4"]["E2Es-DR"]["u1_noise_spread"] == row["u1_noise_spread"]
    assert "u1_noise_spread" not in saved["tables"]["table3"]["E2Es-DR"]
    table = (tmp_path / "run" / "tables.md").read_text()
    assert "| model | CRASH | PASS | SAFETY | CONSER. | u1 UNC. | u2 UNC. | u1 / u2 noise " \
           "spread |" in table
    table4 = table[table.index("### Table 4"):]
    line = [ln for ln in table4.splitlines() if ln.startswith("| E2Es-DR |")][0]
    assert line.endswith(f" {row['u1_noise_spread']:.3f} / {row['u2_noise_spread']:.3f} |")
    capsys.readouterr()

    per = reproduce("driving", plan=plan, noise_draws="per-member", **kw)
    assert ckpt.read_bytes() == trained[0] and ckpt.stat().st_mtime_ns == trained[1]
    a, b = shared["tables"], per["tables"]
    for label in ("V-E2E", "E2Es-DR"):  # no noise in Table 3: the cached runs serve both
        assert a["table3"][label]["seconds"] == b["table3"][label]["seconds"]
    assert b["table4"]["E2Es-DR"]["noise_draws"] == 2
    assert b["table4"]["E2Es-DR"]["shared_noise"] is False
    assert b["table4"]["E2Es-DR"]["seconds"] != a["table4"]["E2Es-DR"]["seconds"]
    assert json.loads((folder / "eval_spread_noise0.5.json").read_text())["shared_noise"] is False
    assert per["noise_process"] == "one draw per member"
    assert "### Table 4 (image noise 0.5, one draw per member)" in (
        tmp_path / "run" / "tables.md").read_text()
    # a rerun of the same process is served by the cache
    again = reproduce("driving", plan=plan, noise_draws="per-member", **kw)
    assert again["tables"]["table4"]["E2Es-DR"]["seconds"] == b["table4"]["E2Es-DR"]["seconds"]
    assert again["tables"]["table4"]["E2Es-DR"]["u2_noise_spread"] == b["table4"]["E2Es-DR"][
        "u2_noise_spread"]


def test_a_shared_trunk_under_per_member_draws_is_named_in_the_title():
    from abnet.reproduce._driving import _process

    tables = {"table3": {"ABNet": {"noise": 0.0, "noise_draws": 1, "members": 10}},
              "table4": {"ABNet": {"noise": 0.5, "noise_draws": 1, "members": 10},
                         "BNet-UP": {"noise": 0.5, "noise_draws": 10, "members": 10},
                         "BNet": {"noise": 0.5, "noise_draws": 1, "members": 1}}}
    assert _process(True, tables) == "one draw per step for the whole model"
    assert _process(False, tables) == ("one draw per member; ABNet: one shared CNN trunk, so "
                                       "one draw")
    del tables["table4"]["ABNet"]
    assert _process(False, tables) == "one draw per member"
