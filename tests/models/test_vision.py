"""Driving vision models: shapes, grouped heads, attention masks, merging, HOCBF margin,
the targets formulation, pooled features and the shared CNN trunk."""

import pytest
import torch

from abnet.envs.driving import Camera, DrivingEnv
from abnet.models import (
    DRIVING_MODELS,
    REGIONS,
    DrivingModel,
    DrivingModelConfig,
    attention_masks,
    build_driving_model,
    merge_driving,
    select_heads,
)
from abnet.nn import CNN_LAYERS, GroupedCNN, certify

B, T = 2, 2


@pytest.fixture(scope="module")
def batch():
    env = DrivingEnv()
    x0, scenario = env.reset(B, seed=3)
    xs, frames = [x0], [env.render(x0)]
    for _ in range(T - 1):
        x, _ = env.step(xs[-1], torch.zeros(B, 2))
        xs.append(x)
        frames.append(env.render(x))
    return torch.stack(frames, 1), torch.stack(xs, 1), scenario  # (B, T, 3, H, W), (B, T, 5)


_SHAPE_CASES = [
    (kind, formulation, pool, trunk)
    for kind in DRIVING_MODELS if kind != "abnet-sc"
    for formulation in ("targets", "direct")
    for pool in ("max", "width", "flatten")
    for trunk in (("per_head", "shared") if kind in ("bnet", "abnet", "abnet-att")
                  else ("per_head",))
]


@pytest.mark.parametrize(("kind", "formulation", "pool", "trunk"), _SHAPE_CASES)
def test_output_shapes(kind, formulation, pool, trunk, batch):
    frames, x, scenario = batch
    members = {"e2e-mcd": 3, "e2e-dr": 3, "bnet-up": 3, "abnet": 4, "abnet-att": 6}.get(kind)
    torch.manual_seed(0)
    model = build_driving_model(kind, members, formulation=formulation, pool=pool, trunk=trunk)
    features = {"max": 64, "width": 64 * 20, "flatten": 64 * 6 * 20}[pool]
    assert model.cnn.out_features == features and model.lstm.in_features == features
    u_star = torch.zeros(B, T, 2)
    out = model(frames, x, scenario, u_expert=u_star)
    # e2e-mcd trains on one dropout pass; its M samples are drawn in eval mode
    m = 1 if kind == "e2e-mcd" else model.members
    assert out.u.shape == (B, T, 2)
    assert out.u_ref.shape == (m, B, T, 2)
    assert (out.members is None) == (m == 1)
    if out.members is not None:
        assert out.members.shape == (m, B, T, 2)
    assert (out.targets is None) == (formulation == "direct")
    if out.targets is not None:
        assert out.targets.shape == (m, B, T, 2)
    assert out.state[0].shape == (m, B, 64) and out.state[1].shape == (m, B, 64)
    assert model.input_copies == (1 if trunk == "shared" else model.members)
    loss = model.loss(out, u_star, x[..., 3:5])
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in model.cnn.parameters())
    if kind == "e2e-mcd":
        model.eval()
        with torch.no_grad():
            out = model(frames, x, scenario)
        assert out.members.shape == (model.members, B, T, 2)
        samples = out.u_ref if out.targets is None else out.targets  # before any clamp
        assert not torch.allclose(samples[0], samples[1])  # dropout stays on at test time


def test_merged_shapes_and_heads_equal_originals(batch):
    frames, x, scenario = batch
    torch.manual_seed(1)
    a = build_driving_model("abnet", 3).eval()
    b = build_driving_model("abnet-att", 2).eval()
    merged = merge_driving(a, b).eval()
    assert merged.kind == "abnet-sc" and merged.members == 5
    assert merged.config.regions == a.config.regions + b.config.regions
    with torch.no_grad():
        out_m, out_a = merged(frames, x, scenario), a(frames, x, scenario)
    # a's heads keep their outputs in the merged model (same lower branch: a's, tie="first").
    torch.testing.assert_close(out_m.members[:3], out_a.members, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_m.info.weights, torch.full((5,), 0.2))
    sub = select_heads(merged, [0, 3])
    assert sub.members == 2 and sub.config.regions == ("full", "full")
    with torch.no_grad():
        out_s = sub(frames, x, scenario)
    torch.testing.assert_close(out_s.u_ref, out_m.u_ref[[0, 3]], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="starting with 0"):
        select_heads(merged, [1, 2])
    with pytest.raises(TypeError, match="driving ABNet"):
        merge_driving(a, build_driving_model("v-e2e"))


def test_attention_masks_route_regions():
    cam = Camera()
    masks = attention_masks(cam)
    assert masks.shape == (len(REGIONS), cam.height, cam.width)
    cols = {r: torch.nonzero(masks[i, 0]).squeeze(1) for i, r in enumerate(REGIONS)}
    mid = cam.width // 2
    assert masks[0].min() == 1  # full image
    # Column bands are constant down the image.
    assert torch.equal(masks, masks[:, :1].expand_as(masks))
    # Left (positive d) is the left of the image; the bands are ordered left to right.
    assert cols["left_most"].max() < cols["left_lane"].max() < mid
    assert cols["centre"].min() < mid < cols["centre"].max()
    assert mid < cols["right_lane"].min() < cols["right_most"].min()
    assert cols["left_most"].min() == 0 and cols["right_most"].max() == cam.width - 1
    # Mirror symmetry of the camera: left and right bands swap under a horizontal flip.
    torch.testing.assert_close(masks[2].flip(-1), masks[4])
    torch.testing.assert_close(masks[1].flip(-1), masks[5])
    # The road edge 10 m ahead (d = +4 m) lies in the left-lane band.
    assert int(round(cam.column_of(4.0, 10.0))) in cols["left_lane"].tolist()
    # ABNet-att head k receives exactly its region of the frame (regions cycle).
    model = build_driving_model("abnet-att", 7, trunk="per_head")
    assert model.config.regions == (*REGIONS, "full")
    frames = torch.rand(1, 1, 3, cam.height, cam.width)
    images = model._images(frames)
    for k, region in enumerate(model.config.regions):
        expected = frames[0, 0] * masks[REGIONS.index(region)]
        torch.testing.assert_close(images[k, 0, 0], expected, atol=0, rtol=0)
    with pytest.raises(ValueError, match="regions must be among"):
        attention_masks(cam, regions=("left",))


def test_fused_control_satisfies_hocbf_margin(batch):
    frames, x, scenario = batch
    torch.manual_seed(4)
    model = build_driving_model("abnet", 4).double().eval()
    with torch.no_grad():
        out = model(frames.double(), x.double(), scenario)
    info = out.info
    xs = x.double().reshape(B * T, 5)
    margin = certify(out.hocbf, xs, out.u.reshape(B * T, 2), info.lower, info.fused_top).margin
    feasible = info.qp.feasible.all(dim=0)
    assert feasible.any()
    assert margin.shape == (B * T, 3)
    assert margin[feasible].min() >= -1e-9
    # Each head's QP solution satisfies its own HOCBF rows as well.
    head_margin = certify(out.hocbf, xs, info.u_heads, info.lower, info.top).margin
    assert head_margin[:, feasible].min() >= -1e-9


def test_model_errors():
    with pytest.raises(ValueError, match="kind must be one of"):
        from abnet.models import DrivingModel, DrivingModelConfig

        DrivingModel(DrivingModelConfig(kind="vit", members=1))
    with pytest.raises(ValueError, match="members must be 1 for 'bnet'"):
        build_driving_model("bnet", 3)
    with pytest.raises(ValueError, match="model must be one of"):
        build_driving_model("abnet-xl")
    with pytest.raises(ValueError, match=r"images must have shape \(2, B, 3, H, W\)"):
        GroupedCNN(2)(torch.zeros(3, 1, 3, 45, 155))


def test_abnet_rejects_incompatible_batch_hocbf(batch):
    from abnet.envs.driving import driving_hocbf

    _, x, scenario = batch
    model = build_driving_model("abnet", 2)
    wrong = driving_hocbf(scenario.road, scenario.obstacle, lane_margin=None)  # J = 1, not 3
    with pytest.raises(ValueError, match="hocbf must match the model's HOCBF"):
        model.barrier(x[:, 0], torch.zeros(2, B, 64), z_lower=torch.zeros(B, 64), hocbf=wrong)


def test_vision_model_fits_one_batch(batch):
    # The training mechanics (CNN -> LSTM -> FC, MSE, Adam 1e-3 as Appendix B.3) can fit a
    # fixed batch: a model that only learns the label mean on real data is a data-scale
    # limit, not a broken gradient path.
    frames, x, scenario = batch
    torch.manual_seed(0)
    model = build_driving_model("v-e2e", dropout=0.0, formulation="direct", pool="flatten")
    target = torch.randn(B, T, 2, generator=torch.Generator().manual_seed(1)) * 0.3
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for _ in range(40):
        loss = model.loss(model(frames, x, scenario), target)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * first


# ------------------------------------------------------------------ targets formulation
U_LO, U_HI = torch.tensor([-4.0, -1.0]), torch.tensor([4.0, 1.0])  # VehicleParams bounds


def _fc_targets(model, frames):
    """(v*, delta*) recomputed from the model's parts: LSTM features -> FC."""
    feats, _ = model.features(frames)
    m = feats.shape[0]
    return model.fc(feats.reshape(m, B * T, -1)).reshape(m, B, T, 2)


def test_targets_derived_control_e2e(batch):
    frames, x, scenario = batch
    torch.manual_seed(5)
    model = build_driving_model("e2e-dr", 2, dropout=0.0, tau=0.2)
    out = model(frames, x, scenario)
    targets = _fc_targets(model, frames)
    torch.testing.assert_close(out.targets, targets, rtol=0, atol=0)
    derived = (targets - x[..., 3:5]) / 0.2
    torch.testing.assert_close(out.u_ref, derived, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out.u, derived.mean(0), rtol=1e-6, atol=1e-6)
    # eval mode: the applied control is the derived one clamped to the control bounds
    model.eval()  # batch norm now uses its running statistics: recompute the targets
    with torch.no_grad():
        out = model(frames, x, scenario)
        derived = (_fc_targets(model, frames) - x[..., 3:5]) / 0.2
    assert ((derived < U_LO) | (derived > U_HI)).any()  # the clamp acts on this batch
    clamped = torch.minimum(torch.maximum(derived, U_LO), U_HI)
    torch.testing.assert_close(out.u_ref, clamped.detach(), rtol=1e-6, atol=1e-6)
    assert (out.u_ref >= U_LO).all() and (out.u_ref <= U_HI).all()


def test_targets_derived_reference_of_barriernet(batch):
    frames, x, scenario = batch
    torch.manual_seed(6)
    model = build_driving_model("bnet", dropout=0.0, reference="derived")
    u_exp = torch.randn(B, T, 2, generator=torch.Generator().manual_seed(7))
    out = model(frames, x, scenario, u_expert=u_exp)  # u_expert unused under "derived"
    derived = (out.targets - x[..., 3:5]) / 0.1
    torch.testing.assert_close(out.u_ref, derived, rtol=1e-6, atol=1e-6)
    # eval: always the derived reference, clamped, even for a teacher-forced model
    forced = build_driving_model("bnet", dropout=0.0).eval()
    forced.load_state_dict(model.state_dict())
    with torch.no_grad():
        out_e = forced(frames, x, scenario, u_expert=u_exp)
    # (from the eval-mode targets: batch norm uses its running statistics there)
    derived_e = (out_e.targets - x[..., 3:5]) / 0.1
    assert (derived_e.abs() > U_HI).any()  # the clamp is exercised
    clamped = torch.minimum(torch.maximum(derived_e, U_LO), U_HI)
    torch.testing.assert_close(out_e.u_ref, clamped, rtol=1e-6, atol=1e-6)


def test_teacher_forcing_uses_expert_control(batch):
    frames, x, scenario = batch
    u_exp = 0.5 * torch.randn(B, T, 2, generator=torch.Generator().manual_seed(9))
    target_grad = {}
    for reference in ("expert", "derived"):
        torch.manual_seed(8)
        # a long tau keeps the derived reference inside the control bounds (QP rows inactive)
        model = build_driving_model("abnet", 3, dropout=0.0, reference=reference, tau=50.0)
        u_in = u_exp.clone().requires_grad_(True)
        out = model(frames, x, scenario, u_expert=u_in)
        if reference == "expert":
            torch.testing.assert_close(out.u_ref, u_exp.expand(3, B, T, 2), rtol=0, atol=0)
        out.u.square().sum().backward(retain_graph=True)
        w = model.barrier.trunk.weights[-1].grad  # columns [v*, delta* | raw penalties]
        target_grad[reference] = w[..., :2].abs().max()
        if reference == "expert":
            assert u_in.grad.abs().max() > 0  # the QP output follows the expert reference
            model.zero_grad()  # the loss still trains the targets through their own terms
            model.loss(out, u_exp, x[..., 3:5]).backward()
            assert model.barrier.trunk.weights[-1].grad[..., :2].abs().max() > 0
        else:
            assert u_in.grad is None
    # teacher forcing: the QP output's gradient does not reach the targets outputs
    assert target_grad["expert"] == 0 and target_grad["derived"] > 0


def _by_hand(kind, out, u_star, labels, aux, scale=(1.0, 1.0, 1.0, 1.0)):
    def mse(a, b, c, s):
        return ((a[..., c] - b[..., c]) ** 2).mean() / s**2

    def term(ctrl, goal):
        return 0.25 * (mse(goal, labels, 0, scale[0]) + mse(goal, labels, 1, scale[1])
                       + mse(ctrl, u_star, 0, scale[2]) + mse(ctrl, u_star, 1, scale[3]))

    g = out.targets
    if kind == "dfb":
        return term(out.u_ref[0], g[0])
    if kind == "e2e-dr":
        return sum(term(out.u_ref[k], g[k]) for k in range(g.shape[0]))
    if kind == "bnet-up":
        return sum(term(out.members[k], g[k]) for k in range(g.shape[0]))
    if kind == "abnet":
        w = out.info.weights
        fused = sum(w[k] * g[k] for k in range(g.shape[0]))
        heads = sum(term(out.members[k], g[k]) for k in range(g.shape[0])) / g.shape[0]
        return term(out.u, fused) + aux * heads
    return term(out.u, g.mean(0))


@pytest.mark.parametrize("kind", ["v-e2e", "e2e-mcd", "e2e-dr", "dfb", "bnet", "bnet-up",
                                  "abnet"])
def test_targets_loss_is_equal_weight_mse(kind, batch):
    frames, x, scenario = batch
    gen = torch.Generator().manual_seed(10)
    u_star, labels = torch.randn(B, T, 2, generator=gen), torch.randn(B, T, 2, generator=gen)
    torch.manual_seed(11)
    members = {"e2e-mcd": 2, "e2e-dr": 2, "bnet-up": 2, "abnet": 3}.get(kind)
    model = build_driving_model(kind, members, aux=0.5, reference="derived")
    with torch.no_grad():
        if model.barrier is not None:  # unequal fusion weights
            model.barrier.theta.copy_(torch.linspace(-1, 1, model.members))
        out = model(frames, x, scenario)
        loss = model.loss(out, u_star, labels)
    torch.testing.assert_close(loss, _by_hand(kind, out, u_star, labels, 0.5))
    with pytest.raises(ValueError, match="targets .* is required by the loss"):
        model.loss(out, u_star)


@pytest.mark.parametrize("kind", ["v-e2e", "bnet", "abnet"])
def test_loss_scale_divides_each_quantity(kind, batch):
    frames, x, scenario = batch
    gen = torch.Generator().manual_seed(12)
    u_star, labels = torch.randn(B, T, 2, generator=gen), torch.randn(B, T, 2, generator=gen)
    scale = (0.5, 0.05, 2.0, 0.1)
    torch.manual_seed(11)
    model = build_driving_model(kind, 3 if kind == "abnet" else None, aux=0.5,
                                loss_scale=scale)
    with torch.no_grad():
        out = model(frames, x, scenario)
        loss = model.loss(out, u_star, labels)
    torch.testing.assert_close(loss, _by_hand(kind, out, u_star, labels, 0.5, scale))
    assert not torch.isclose(loss, _by_hand(kind, out, u_star, labels, 0.5))
    direct = build_driving_model(kind, 3 if kind == "abnet" else None, aux=0.0,
                                 formulation="direct", loss_scale=scale)
    with torch.no_grad():
        out = direct(frames, x, scenario)
        err = (out.u - u_star) / torch.tensor(scale[2:])
        torch.testing.assert_close(direct.loss(out, u_star), err.square().mean())


@pytest.mark.parametrize("bad", [(1.0, 1.0, 1.0), (1.0, 0.0, 1.0, 1.0),
                                 (1.0, float("nan"), 1.0, 1.0)])
def test_bad_loss_scale_is_named(bad):
    with pytest.raises(ValueError, match="loss_scale must be four positive numbers"):
        DrivingModelConfig(kind="bnet", members=1, loss_scale=bad)


# Seeded values of the driving models before the targets formulation existed
# (float64; u.sum(), |u|.sum(), |u_ref|.sum(), loss): the direct formulation is unchanged.
_DIRECT_REFERENCE = {
    "v-e2e": (-0.2350194923894055, 0.29197653225794323, 0.29197653225794323, 0.9930551248111829),
    "e2e-mcd": (-0.33958141788389357, 0.3715672712611453, 1.2932769743457642,
                0.9703640784450815),
    "e2e-dr": (0.3174113439430812, 0.3958912157475181, 2.9730073124894187, 3.1360625634240074),
    "dfb": (-5.51941150065756, 7.862805963541392, 0.29197653225794323, 0.9930551248111829),
    "bnet": (-0.41692547700565885, 0.41692547700565885, 0.41692547700565885, 0.915483698451562),
    "bnet-up": (0.7646050732608454, 0.7646050732608454, 2.411520771648865, 2.9374263985312603),
    "abnet": (0.5627701953430861, 0.5627701953430861, 2.411520771648865, 2.932371204907276),
    "abnet-att": (0.5624554109833887, 0.5624554109833887, 2.4105764185697733,
                  2.931949543234764),
    "abnet-sc": (0.5068667505859943, 0.5068667505859943, 2.3266583737658113,
                 2.8348740931676844),
}


@pytest.mark.parametrize("kind", list(_DIRECT_REFERENCE))
def test_direct_formulation_matches_seeded_reference(kind, batch):
    frames, x, scenario = batch
    frames, x = frames.double(), x.double()
    u_star = torch.randn(B, T, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    direct = {"formulation": "direct", "pool": "flatten", "batch_norm": False, "dropout": 0.3,
              "trunk": "per_head", "constant_lower": False, "lower_floor": 0.0,
              "lane_margin": 1.0}
    members = {"e2e-mcd": 3, "e2e-dr": 3, "bnet-up": 3, "abnet": 3, "abnet-att": 3}
    torch.manual_seed(11)
    if kind == "abnet-sc":
        model = merge_driving(build_driving_model("abnet", 2, **direct),
                              build_driving_model("abnet-att", 2, **direct))
    else:
        model = build_driving_model(kind, members.get(kind), **direct)
    model = model.double().eval()
    torch.manual_seed(12)
    with torch.no_grad():
        out = model(frames, x, scenario)
        loss = model.loss(out, u_star)
    got = (out.u.sum().item(), out.u.abs().sum().item(), out.u_ref.abs().sum().item(),
           loss.item())
    assert got == pytest.approx(_DIRECT_REFERENCE[kind], rel=1e-9, abs=1e-12)
    assert out.targets is None


def test_config_round_trip_and_old_dicts(batch):
    frames, x, scenario = batch
    cfg = DrivingModelConfig(kind="abnet-sc", members=3, regions=("full", "centre", "full"),
                             tau=0.2, reference="derived", labels="current", pool="width",
                             trunk="shared", trunk_of=(0, 1, 1))
    assert DrivingModelConfig.from_dict(cfg.to_dict()) == cfg
    import json

    assert DrivingModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    defaults = DrivingModelConfig(kind="abnet", members=2)
    assert (defaults.formulation, defaults.tau, defaults.reference, defaults.labels,
            defaults.pool, defaults.trunk) == ("targets", 0.1, "derived", "next", "width",
                                               "shared")
    assert [DrivingModelConfig(kind=k, members=1).pool for k in ("v-e2e", "dfb", "bnet")] == [
        "width", "width", "width"]
    # the kinds' defaults: a CNN per member outside the ABNets; dropout only for MC dropout
    assert DrivingModelConfig(kind="e2e-dr", members=2).trunk == "per_head"
    assert DrivingModelConfig(kind="e2e-mcd", members=2).dropout == 0.1
    assert DrivingModelConfig(kind="bnet", members=1).dropout == 0.0
    # a configuration saved before these fields existed rebuilds the model it came from
    torch.manual_seed(13)
    old_model = build_driving_model("abnet", 2, formulation="direct", pool="flatten",
                                    trunk="per_head", batch_norm=False, dropout=0.3).eval()
    old = old_model.config.to_dict()
    for key in ("formulation", "tau", "reference", "labels", "pool", "trunk", "trunk_of",
                "batch_norm", "target_loc", "target_scale"):
        del old[key]
    loaded = DrivingModelConfig.from_dict(old)
    assert (loaded.formulation, loaded.pool, loaded.trunk) == ("direct", "flatten", "per_head")
    model = DrivingModel(loaded).eval()
    model.load_state_dict(old_model.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(model(frames, x, scenario).u, old_model(frames, x, scenario).u,
                                   rtol=0, atol=0)


# ------------------------------------------------------------------ pooling and trunks
def _receptive_columns(j, clip=True):
    """Image columns that feed feature-map column j (Appendix B.3 layers)."""
    lo = hi = j
    for _, _, k, s, p in reversed(CNN_LAYERS):
        lo, hi = lo * s - p, hi * s - p + k - 1
    return (max(lo, 0), hi) if clip else (lo, hi)


def test_shared_trunk_heads_see_only_their_band(batch):
    frames, _, _ = batch
    torch.manual_seed(15)
    model = build_driving_model("abnet-att", 6, trunk="shared", dropout=0.0).eval()
    assert model.cnn.heads == 1 and model.input_copies == 1
    masks = attention_masks(Camera())
    width = frames.shape[-1]
    with torch.no_grad():
        base, _ = model.features(frames)
    tested = 0
    for k, region in enumerate(model.config.regions):
        image_cols = torch.nonzero(masks[REGIONS.index(region), 0]).squeeze(1)
        # each band column selects the feature column whose receptive field it is nearest the
        # centre of
        centres = torch.tensor([sum(_receptive_columns(j, clip=False)) / 2 for j in range(20)])
        feat_cols = sorted({int((centres - c).abs().argmin()) for c in image_cols})
        seen = torch.zeros(width, dtype=torch.bool)
        for j in feat_cols:
            lo, hi = _receptive_columns(j)
            seen[lo:hi + 1] = True
        if seen.all():
            continue
        noisy = frames.clone()
        noisy[..., ~seen] = torch.rand_like(noisy[..., ~seen])
        with torch.no_grad():
            feats, _ = model.features(noisy)
        torch.testing.assert_close(feats[k], base[k], rtol=0, atol=0)
        assert not torch.allclose(feats[0], base[0])  # the "full" head sees the change
        tested += 1
    assert tested >= 4
    # "full" heads (abnet) pool the whole feature map: the same features for every head
    full = build_driving_model("abnet", 3, trunk="shared", dropout=0.0).eval()
    images = frames.reshape(1, B * T, *frames.shape[2:])
    with torch.no_grad():
        pooled = full._shared_features(images)
        torch.testing.assert_close(pooled, full.cnn(images).expand(3, -1, -1), rtol=0, atol=0)


def test_shared_trunk_merge_and_select(batch):
    frames, x, scenario = batch
    torch.manual_seed(16)
    a = build_driving_model("abnet", 2, trunk="shared").eval()
    b = build_driving_model("abnet-att", 3, trunk="shared").eval()
    merged = merge_driving(a, b).eval()
    assert merged.config.trunk_of == (0, 0, 1, 1, 1) and merged.cnn.heads == 2
    with torch.no_grad():
        out_m, out_a, out_b = (m(frames, x, scenario) for m in (merged, a, b))
    torch.testing.assert_close(out_m.targets[:2], out_a.targets, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_m.targets[2:], out_b.targets, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_m.members[:2], out_a.members, atol=1e-5, rtol=1e-5)
    sub = select_heads(merged, [0, 3])
    assert sub.config.trunk_of == (0, 1) and sub.config.regions == ("full", "left_most")
    sub1 = select_heads(merged, [0, 1])
    assert sub1.config.trunk_of == (0, 0) and sub1.cnn.heads == 1
    with torch.no_grad():
        out_s = sub(frames, x, scenario)
    torch.testing.assert_close(out_s.targets, out_m.targets[[0, 3]], atol=1e-5, rtol=1e-5)
    round_trip = DrivingModel(DrivingModelConfig.from_dict(merged.config.to_dict()))
    round_trip.load_state_dict(merged.state_dict())
    with pytest.raises(ValueError, match="merge_driving needs the same trunk"):
        merge_driving(a, build_driving_model("abnet", 2, trunk="per_head"))


def test_new_option_errors(batch):
    frames, x, scenario = batch
    for name, value in (("formulation", "controls"), ("reference", "teacher"),
                        ("labels", "previous"), ("pool", "mean"), ("trunk", "one")):
        with pytest.raises(ValueError, match=f"{name} must be one of"):
            DrivingModelConfig(kind="abnet", members=2, **{name: value})
    with pytest.raises(ValueError, match="tau must be a positive number"):
        DrivingModelConfig(kind="abnet", members=2, tau=0.0)
    with pytest.raises(ValueError, match="trunk_of is only defined for trunk='shared'"):
        DrivingModelConfig(kind="abnet", members=2, trunk="per_head", trunk_of=(0, 0))
    with pytest.raises(ValueError, match="trunk='shared' is defined for"):
        build_driving_model("e2e-dr", 2, trunk="shared")
    with pytest.raises(ValueError, match="trunk_of must give each of the 2 heads"):
        build_driving_model("abnet", 2, trunk="shared", trunk_of=(0, 2))
    model = build_driving_model("abnet", 2, reference="expert")
    with pytest.raises(ValueError, match=r"u_expert \(B, T, 2\) is required in training"):
        model(frames, x, scenario)
    with pytest.raises(ValueError, match=r"u_expert must have shape \(2, 2, 2\) from x"):
        model(frames, x, scenario, u_expert=torch.zeros(B, 1, 2))
    direct = build_driving_model("v-e2e", formulation="direct")
    targets_model = build_driving_model("v-e2e")
    out = direct(frames, x, scenario)
    with pytest.raises(ValueError, match="out has no targets"):
        targets_model.loss(out, torch.zeros(B, T, 2), torch.zeros(B, T, 2))
    with pytest.raises(ValueError, match=r"targets must have the shape of u_star \(2, 2, 2\)"):
        targets_model.loss(targets_model(frames, x, scenario), torch.zeros(B, T, 2),
                           torch.zeros(B, 2))
    shared = build_driving_model("abnet", 2, trunk="shared")
    with pytest.raises(ValueError, match=r"frames must have shape .* or \(1, B, T, 3, H, W\)"):
        shared(frames.expand(2, *frames.shape), x, scenario, u_expert=torch.zeros(B, T, 2))


def test_batch_norm_is_per_head_and_survives_merge_and_select(batch):
    frames, x, scenario = batch
    torch.manual_seed(17)
    cnn = GroupedCNN(2, dropout=0.0, batch_norm=True, pool="max")
    images = torch.rand(2, 6, 3, 45, 155)
    cnn.train()
    got = cnn(images)  # batch statistics, per head
    for k in range(2):
        single = GroupedCNN(1, dropout=0.0, batch_norm=True, pool="max").train()
        with torch.no_grad():
            for (c1, n1), (c2, n2) in zip(zip(single.convs, single.norms, strict=True),
                                          zip(cnn.convs, cnn.norms, strict=True), strict=True):
                o = c1.weight.shape[0]
                c1.weight.copy_(c2.weight[k * o:(k + 1) * o])
                c1.bias.copy_(c2.bias[k * o:(k + 1) * o])
                n1.weight.copy_(n2.weight[k * o:(k + 1) * o])
                n1.bias.copy_(n2.bias[k * o:(k + 1) * o])
        torch.testing.assert_close(single(images[k:k + 1])[0], got[k], atol=1e-5, rtol=1e-5)
    # running statistics move away from (0, 1) in training and are carried by merge/select
    a, b = build_driving_model("abnet", 2), build_driving_model("abnet-att", 2)
    for m in (a, b):
        m.train()
        with torch.no_grad():
            m(frames, x, scenario, u_expert=torch.zeros(B, T, 2))
        m.eval()
    assert not torch.allclose(a.cnn.norms[0].running_mean, torch.zeros(1))
    merged = merge_driving(a, b).eval()
    sub = select_heads(merged, [0, 2])
    with torch.no_grad():
        out_m, out_a, out_b, out_s = (m(frames, x, scenario) for m in (merged, a, b, sub))
    torch.testing.assert_close(out_m.targets[:2], out_a.targets, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_m.targets[2:], out_b.targets, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_s.targets, out_m.targets[[0, 2]], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="merge_driving needs the same batch_norm"):
        merge_driving(a, build_driving_model("abnet", 2, batch_norm=False))


def test_targets_are_placed_by_loc_and_scale(batch):
    frames, x, scenario = batch
    torch.manual_seed(18)
    plain = build_driving_model("bnet", dropout=0.0).eval()
    placed = build_driving_model("bnet", dropout=0.0, target_loc=(8.0, 0.01),
                                 target_scale=(0.2, 0.05)).eval()
    placed.load_state_dict(plain.state_dict())
    with torch.no_grad():
        raw, out = plain(frames, x, scenario).targets, placed(frames, x, scenario)
    want = torch.tensor([8.0, 0.01]) + torch.tensor([0.2, 0.05]) * raw
    torch.testing.assert_close(out.targets, want)
    derived = ((want - x[..., 3:5]) / 0.1).clamp(U_LO, U_HI)
    torch.testing.assert_close(out.u_ref, derived, atol=1e-5, rtol=1e-5)
    again = DrivingModelConfig.from_dict(placed.config.to_dict())
    assert again == placed.config and again.target_scale == (0.2, 0.05)
    with pytest.raises(ValueError, match="target_scale must be positive"):
        DrivingModelConfig(kind="bnet", members=1, target_scale=(0.0, 1.0))


@pytest.mark.parametrize("kind", list(DRIVING_MODELS))
def test_each_kind_is_the_paper_model_class_of_the_robots(kind):
    from abnet.models import MODELS

    state_name = {"v-e2e": "e2e", "abnet-att": "abnet", "abnet-sc": "abnet"}.get(kind, kind)
    model = build_driving_model(kind, members=1 if kind in ("v-e2e", "dfb", "bnet") else 2)
    assert type(model.policy) is MODELS[state_name].factory
    assert (model.barrier is None) == (model.fc is not None)


def test_state_dict_of_earlier_key_names_loads(batch):
    frames, x, scenario = batch
    for kind in ("e2e-dr", "abnet"):
        torch.manual_seed(5)
        model = build_driving_model(kind, members=2).eval()
        head = "fc" if model.fc is not None else "barrier"
        old = {k.replace("policy.net.", f"{head}.", 1): v for k, v in model.state_dict().items()}
        assert any(k.startswith(f"{head}.") for k in old)
        torch.manual_seed(6)
        fresh = build_driving_model(kind, members=2).eval()
        fresh.load_state_dict(old)
        with torch.no_grad():
            torch.testing.assert_close(fresh(frames, x, scenario).u, model(frames, x, scenario).u,
                                       rtol=0, atol=0)


@pytest.mark.parametrize(("kind", "options"), [
    ("e2e-dr", {}), ("bnet-up", {}), ("abnet-att", {"trunk": "per_head"})])
def test_ensemble_members_strategy_equals_grouped(kind, options, batch, tmp_path):
    """The several-CNN models trained member by member compute what the grouped convolution
    does (loss, every gradient, the features in eval mode, with per-member noisy copies),
    from the same weights; the state dict and its checkpoint do not depend on the strategy."""
    from abnet.checkpoint import load_driving_model, save_driving_model

    frames, x, scenario = batch
    u_star = torch.zeros(B, T, 2)
    torch.manual_seed(24)
    grouped = build_driving_model(kind, 3, **options).train()
    grouped.to(memory_format=torch.channels_last)
    grouped.cnn.strategy = "grouped"
    members = build_driving_model(kind, 3, **options).train()
    members.load_state_dict(grouped.state_dict())
    members.to(memory_format=torch.channels_last)
    members.cnn.strategy = "members"
    losses, grads = [], []
    for model in (grouped, members):
        loss = model.training_loss(frames, x, scenario, u_star, x[..., 3:5])
        loss.backward()
        losses.append(loss.detach())
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-5, atol=0)
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 0
    scale = max(float(g.abs().max()) for g in grads[0].values())
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, rtol=1e-4, atol=1e-5 * scale, msg=name)
    state_g, state_m = grouped.state_dict(), members.state_dict()
    assert {k: v.shape for k, v in state_g.items()} == {k: v.shape for k, v in state_m.items()}
    for k, v in state_g.items():  # the running statistics moved alike
        torch.testing.assert_close(state_m[k], v, rtol=1e-5, atol=1e-6, msg=k)
    save_driving_model(grouped, tmp_path / "ckpt")
    loaded, _ = load_driving_model(tmp_path / "ckpt")
    noisy = (frames + 0.1 * torch.randn(3, *frames.shape,
                                        generator=torch.Generator().manual_seed(2))).clamp(0, 1)
    grouped.eval()
    with torch.no_grad():
        ref = grouped(noisy, x, scenario).targets
        for strategy in ("grouped", "members", "auto"):
            loaded.cnn.strategy = strategy
            torch.testing.assert_close(loaded(noisy, x, scenario).targets, ref,
                                       rtol=1e-5, atol=1e-5)
