"""Driving vision models: shapes, grouped heads, attention masks, merging, HOCBF margin."""

import pytest
import torch
from torch import nn

from abnet.envs.driving import Camera, DrivingEnv
from abnet.nn import certify
from abnet.train._driving_models import (
    CNN_LAYERS,
    DRIVING_MODELS,
    REGIONS,
    GroupedCNN,
    StackedLSTM,
    attention_masks,
    build_driving_model,
    merge_driving,
    select_heads,
)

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


@pytest.mark.parametrize("kind", [k for k in DRIVING_MODELS if k != "abnet-sc"])
def test_output_shapes(kind, batch):
    frames, x, scenario = batch
    members = {"e2e-mcd": 3, "e2e-dr": 3, "bnet-up": 3, "abnet": 4, "abnet-att": 6}.get(kind)
    torch.manual_seed(0)
    model = build_driving_model(kind, members)
    out = model(frames, x, scenario)
    m = model.members
    assert out.u.shape == (B, T, 2)
    assert out.u_ref.shape == (m, B, T, 2)
    assert (out.members is None) == (m == 1)
    if out.members is not None:
        assert out.members.shape == (m, B, T, 2)
    assert out.state[0].shape == (m, B, 64) and out.state[1].shape == (m, B, 64)
    loss = model.loss(out, torch.zeros(B, T, 2))
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in model.cnn.parameters())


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


def test_grouped_cnn_equals_separate_cnns():
    heads = 3
    torch.manual_seed(2)
    grouped = GroupedCNN(heads, dropout=0.0, image_shape=(45, 155)).double()
    images = torch.rand(heads, 2, 3, 45, 155, dtype=torch.float64)
    out = grouped(images)
    assert out.shape == (heads, 2, grouped.out_features) and grouped.out_features == 64 * 6 * 20
    for k in range(heads):
        layers = []
        for conv, (i, o, ker, s, p) in zip(grouped.convs, CNN_LAYERS, strict=True):
            c = nn.Conv2d(i, o, ker, s, p).double()
            with torch.no_grad():
                c.weight.copy_(conv.weight[k * o:(k + 1) * o])
                c.bias.copy_(conv.bias[k * o:(k + 1) * o])
            layers += [c, nn.ReLU()]
        ref = nn.Sequential(*layers)(images[k]).flatten(1)
        torch.testing.assert_close(out[k], ref, atol=1e-10, rtol=0)


def test_stacked_lstm_equals_torch_lstm():
    torch.manual_seed(3)
    stacked = StackedLSTM(2, 5, 4).double()
    x = torch.randn(2, 3, 6, 5, dtype=torch.float64)
    y, (h, c) = stacked(x)
    for k in range(2):
        ref = nn.LSTM(5, 4, batch_first=True).double()
        with torch.no_grad():
            ref.weight_ih_l0.copy_(stacked.weight_ih[k].T)
            ref.weight_hh_l0.copy_(stacked.weight_hh[k].T)
            ref.bias_ih_l0.copy_(stacked.bias[k, 0])
            ref.bias_hh_l0.zero_()
        y_ref, (h_ref, c_ref) = ref(x[k])
        torch.testing.assert_close(y[k], y_ref, atol=1e-12, rtol=0)
        torch.testing.assert_close(h[k], h_ref[0], atol=1e-12, rtol=0)
    # Carrying the state over two calls equals one call over the whole sequence.
    y1, s1 = stacked(x[:, :, :2])
    y2, _ = stacked(x[:, :, 2:], s1)
    torch.testing.assert_close(torch.cat([y1, y2], 2), y, atol=1e-12, rtol=0)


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
    model = build_driving_model("abnet-att", 7)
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
        from abnet.train._driving_models import DrivingModel, DrivingModelConfig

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
    model = build_driving_model("v-e2e", dropout=0.0)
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
