"""Driving: tiny end-to-end training, closed-loop evaluation and image noise."""

import json

import pytest
import torch

from abnet.checkpoint import load_driving_model
from abnet.eval._driving import evaluate_driving, image_noise
from abnet.train._driving import train_driving

KEYS = ("crash_rate", "pass_rate", "safety", "conservativeness_mean", "conservativeness_std",
        "u1_uncertainty", "u2_uncertainty")


def test_train_then_closed_loop(driving_episodes, tmp_path):
    out = tmp_path / "abnet"
    res = train_driving("abnet", out=out, heads=2, data=driving_episodes, epochs=1, batch_size=2,
                        seq_len=6, progress=False)
    assert len(res.history) == 1 and res.history[0]["train_loss"] > 0
    assert res.checkpoint.is_file()
    # A rerun finds the finished checkpoint and trains nothing more.
    again = train_driving("abnet", out=out, heads=2, data=driving_episodes, epochs=1, batch_size=2,
                          seq_len=6, progress=False)
    assert again.history == res.history
    for a, b in zip(again.model.parameters(), res.model.parameters(), strict=True):
        assert torch.equal(a, b)
    model, payload = load_driving_model(out)
    assert model.kind == "abnet" and model.members == 2 and payload["finalized"]

    path = tmp_path / "eval.json"
    result = evaluate_driving(out, runs=4, steps=8, noise=0.5, json_path=path, progress=False)
    saved = json.loads(path.read_text())
    for key in KEYS:
        assert isinstance(saved[key], float), key
    assert 0.0 <= saved["crash_rate"] <= 1.0 and 0.0 <= saved["pass_rate"] <= 1.0
    assert saved["runs"] == 4 and saved["noise"] == 0.5
    assert result.states.shape == (9, 4, 5) and result.controls.shape == (8, 4, 2)
    # SAFETY is the minimum, CONSER. the mean of the per-run minima of b.
    assert saved["safety"] <= saved["conservativeness_mean"]
    u_std = result.controls.std(dim=1, correction=0).mean(0)
    assert saved["u1_uncertainty"] == pytest.approx(float(u_std[0]))
    # the car centre's distance from the nearer road edge (the roads are 8 m wide)
    edge = 4.0 - result.states[..., 1].abs()
    assert saved["min_edge_distance"] == pytest.approx(float(edge.min()), rel=1e-6)
    assert saved["off_road_rate"] == float((edge.amin(0) < 0).double().mean())
    # Deterministic given the seed.
    again = evaluate_driving(model, runs=4, steps=8, noise=0.5, progress=False)
    assert torch.equal(again.controls, result.controls)


def test_train_errors(tmp_path):
    with pytest.raises(ValueError, match="abnet-sc is merged"):
        train_driving("abnet-sc", out=tmp_path)
    with pytest.raises(ValueError, match="seq_len must be a positive int"):
        train_driving("bnet", out=tmp_path, seq_len=0)


def test_image_noise():
    gen = torch.Generator().manual_seed(0)
    frames = torch.full((2, 3, 4, 5), 0.5)
    noisy = image_noise(frames, 0.3, 3, gen, shared=False)
    assert noisy.shape == (3, 2, 3, 4, 5)
    assert noisy.min() >= 0.2 - 1e-6 and noisy.max() <= 0.8 + 1e-6
    assert (noisy - 0.5).abs().max() > 0.25  # the whole ±0.3 range is used
    assert not torch.equal(noisy[0], noisy[1])  # one draw per member
    shared = image_noise(frames, 0.3, 3, gen)  # the default: one camera
    assert torch.equal(shared[0], shared[1]) and torch.equal(shared[0], shared[2])
    assert (shared - 0.5).abs().max() > 0.25
    clipped = image_noise(torch.ones(1, 3, 4, 5), 0.5, 1, gen)
    assert clipped.max() <= 1.0 and clipped.min() >= 0.5
    assert torch.equal(image_noise(frames, 0.0, 2), frames.expand(2, *frames.shape))
    with pytest.raises(ValueError, match="level must be a non-negative number"):
        image_noise(frames, -0.1, 1)


@pytest.mark.parametrize("kind", ["v-e2e", "bnet"])
def test_closed_loop_derives_the_control_from_the_state_it_reaches(kind):
    """Targets formulation: the model's (v*, delta*) minus the run's own current (v, delta)."""
    from abnet.envs.driving import DrivingEnv
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model

    torch.manual_seed(0)
    model = build_driving_model(kind)
    assert model.config.formulation == "targets"
    res = closed_loop_driving(model, runs=3, steps=4, seed=5)
    env = DrivingEnv()
    _, scenario = env.reset(3, seed=5)
    state = None
    for k in range(4):
        x = res.states[k]
        with torch.no_grad():
            out = model(env.render(x)[:, None], x[:, None], scenario, state)
        state = out.state
        derived = ((out.targets[0, :, 0] - x[:, 3:5]) / model.config.tau).clamp(
            torch.tensor([-4.0, -1.0]), torch.tensor([4.0, 1.0]))
        if kind == "v-e2e":
            torch.testing.assert_close(res.controls[k], derived)
        else:  # the QP's reference is the derived control
            torch.testing.assert_close(out.u_ref[0, :, 0], derived)
        torch.testing.assert_close(res.controls[k], out.u[:, 0])
    assert not torch.equal(res.states[1][:, 3:5], res.states[0][:, 3:5])  # v, delta move


def test_repeats_run_copies_of_each_scenario_that_differ_only_in_noise():
    from abnet.envs.driving import DrivingEnv
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model

    torch.manual_seed(0)
    model = build_driving_model("v-e2e")
    clean = closed_loop_driving(model, runs=4, steps=3, seed=5, repeats=2)
    x0, scenario = DrivingEnv().reset(2, seed=5)
    assert torch.equal(clean.states[0], x0[torch.tensor([0, 0, 1, 1])])
    assert torch.equal(clean.obstacle[::2], clean.obstacle[1::2])
    assert torch.equal(clean.obstacle[::2, 1], scenario.obstacle.d0)
    assert torch.equal(clean.controls[:, ::2], clean.controls[:, 1::2])  # no noise: identical
    noisy = closed_loop_driving(model, runs=4, steps=3, seed=5, repeats=2, noise=0.5)
    assert not torch.equal(noisy.controls[:, ::2], noisy.controls[:, 1::2])
    with pytest.raises(ValueError, match="repeats must be a positive int that divides runs = 4"):
        closed_loop_driving(model, runs=4, steps=1, repeats=3)


def test_noise_draws_per_step_follow_the_trunk():
    """Heads on one shared CNN trunk see one noisy image: the metrics say so."""
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model

    torch.manual_seed(0)
    per_head = build_driving_model("abnet", 2, trunk="per_head")
    shared = build_driving_model("abnet", 2, trunk="shared")
    draws = {
        "per_head": closed_loop_driving(per_head, runs=2, steps=1, noise=0.5,
                                        shared_noise=False).metrics,
        "per_head_shared": closed_loop_driving(per_head, runs=2, steps=1, noise=0.5).metrics,
        "shared_trunk": closed_loop_driving(shared, runs=2, steps=1, noise=0.5,
                                            shared_noise=False).metrics,
        "clean": closed_loop_driving(per_head, runs=2, steps=1, shared_noise=False).metrics,
    }
    assert {k: m["noise_draws"] for k, m in draws.items()} == {
        "per_head": 2, "per_head_shared": 1, "shared_trunk": 1, "clean": 1}
    assert draws["per_head_shared"]["shared_noise"] is True
    assert draws["per_head"]["shared_noise"] is False


@pytest.mark.parametrize("shared", [True, False])
def test_driving_members_see_one_image_draw_or_one_each(shared):
    """The images the model takes: one noisy copy for all members by default (one camera),
    one draw each with shared_noise=False."""
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model

    torch.manual_seed(0)
    model = build_driving_model("e2e-dr", 3)
    seen = []
    model.register_forward_pre_hook(lambda module, args: seen.append(args[0].clone()))
    kw = {} if shared else {"shared_noise": False}
    res = closed_loop_driving(model, runs=2, steps=2, noise=0.5, **kw)
    assert len(seen) == 2 and seen[0].shape[:3] == (3, 2, 1)  # (copies, N, 1, 3, H, W)
    for images in seen:
        same = torch.equal(images[0], images[1]) and torch.equal(images[1], images[2])
        assert same is shared
        assert not torch.equal(images[0, 0], images[0, 1])  # the runs differ
    assert res.metrics["noise_draws"] == (1 if shared else 3)
    with pytest.raises(TypeError, match="shared_noise must be a bool, got str"):
        closed_loop_driving(model, runs=1, steps=1, shared_noise="per-member")


def test_certificate_rates_count_runs_per_first_failure():
    from abnet.eval._driving import _certificate_rates

    codes = [torch.tensor([0, 2, 0, 3]), torch.tensor([0, 0, 4, 2])]  # (N=4) per step
    assert _certificate_rates(codes, 2) == {
        "certified_rate": 0.25, "outside_c_rate": 0.5, "relaxed_rate": 0.25}
    assert _certificate_rates([], 2) == {
        "certified_rate": None, "outside_c_rate": None, "relaxed_rate": None}


def test_closed_loop_certificate_matches_certify_step_by_step():
    """The per-step certificate of BNet equals abnet.nn.certify on the states it reached; the
    lower-penalty floor puts the initial states inside C_1, a small penalty without it does
    not; models without a certificate report None."""
    from abnet.envs.driving import DrivingEnv
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model
    from abnet.nn import FAILURES, certify

    torch.manual_seed(0)
    model = build_driving_model("bnet")
    res = closed_loop_driving(model, runs=4, steps=3, seed=5)
    env = DrivingEnv()
    _, scenario = env.reset(4, seed=5)
    state, codes = None, []
    for k in range(3):
        x = res.states[k]
        with torch.no_grad():
            out = model(env.render(x)[:, None], x[:, None], scenario, state)
        state, info = out.state, out.info
        cert = certify(out.hocbf, x, out.u[:, 0], info.lower, info.fused_top,
                       qp_feasible=info.qp.feasible.all(0))
        codes.append(cert.failed)
        if k == 0:
            assert (cert.psi[:, :, 1] >= 0).all()  # every initial state inside C_1
    codes = torch.stack(codes)
    assert res.metrics["certified_rate"] == float((codes == 0).all(0).double().mean())
    assert res.metrics["outside_c_rate"] == float(
        (codes == FAILURES.index("psi")).any(0).double().mean())
    torch.manual_seed(0)
    small = build_driving_model("bnet", lower_floor=0.0, penalty_scale=0.01)
    low = closed_loop_driving(small, runs=4, steps=1, seed=5).metrics
    assert low["outside_c_rate"] == 1.0 and low["certified_rate"] == 0.0
    e2e = closed_loop_driving(build_driving_model("v-e2e"), runs=2, steps=1).metrics
    assert e2e["certified_rate"] is None and e2e["outside_c_rate"] is None
