"""The vision backbones of abnet.nn against torch's own layers (Appendix B.3 sizes)."""

import copy

import pytest
import torch
from torch import nn

from abnet.nn import CNN_LAYERS, GroupedCNN, StackedLSTM
from abnet.nn._vision import MEMBER_MIN_BATCH, STRATEGIES


@pytest.mark.parametrize("strategy", ["grouped", "members"])
def test_grouped_cnn_equals_separate_cnns(strategy):
    heads = 3
    torch.manual_seed(2)
    grouped = GroupedCNN(heads, dropout=0.0, image_shape=(45, 155), strategy=strategy).double()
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


def test_grouped_cnn_pools_the_last_feature_map():
    torch.manual_seed(14)
    images = torch.rand(2, 3, 3, 45, 155, dtype=torch.float64)
    flat = GroupedCNN(2, dropout=0.0).double()
    fmap = flat(images).reshape(2, 3, 64, 6, 20)
    for pool, expected in (("max", fmap.amax(dim=(-2, -1))),
                           ("width", fmap.amax(dim=-2).reshape(2, 3, 64 * 20))):
        cnn = GroupedCNN(2, dropout=0.0, pool=pool).double()
        cnn.load_state_dict(flat.state_dict())
        assert cnn.out_features == expected.shape[-1]
        torch.testing.assert_close(cnn(images), expected, rtol=0, atol=0)
    assert flat.stride == 8
    with pytest.raises(ValueError, match="pool must be one of"):
        GroupedCNN(1, pool="mean")


def _step(cnn, images):
    """Features, parameter gradients and buffers after one forward/backward."""
    cnn.zero_grad(set_to_none=True)
    out = cnn(images)
    (out * torch.linspace(-1, 1, out.shape[-1], dtype=out.dtype)).square().sum().backward()
    return out.detach(), [p.grad for p in cnn.parameters()], [b.clone() for b in cnn.buffers()]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("batch_norm", [True, False])
@pytest.mark.parametrize("same", [True, False], ids=["same-frames", "own-frames"])
def test_members_strategy_equals_grouped(dtype, batch_norm, same):
    """Member by member = one grouped convolution, forward, backward and running statistics,
    in training (batch statistics) and then in eval mode (the running ones), for the same
    weights; each checked against the other strategy run on a copy of the module."""
    torch.manual_seed(21)
    grouped = GroupedCNN(3, dropout=0.0, batch_norm=batch_norm, pool="width",
                         image_shape=(21, 37), strategy="grouped").to(dtype)
    grouped.to(memory_format=torch.channels_last)
    members = copy.deepcopy(grouped)
    members.strategy = "members"
    if same:  # every head reads the same frames, as the unmasked ensembles do
        images = torch.rand(1, 4, 3, 21, 37, dtype=dtype).expand(3, 4, 3, 21, 37)
    else:
        images = torch.rand(3, 4, 3, 21, 37, dtype=dtype)
    # float64: the same numbers; float32: the kernels round differently (gradients compared
    # on the scale of the largest one: a conv bias before a batch norm has a gradient of
    # zero up to rounding)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for mode in ("train", "train", "eval"):
        for cnn in (grouped, members):
            cnn.train(mode == "train")
        (out_g, grads_g, bufs_g), (out_m, grads_m, bufs_m) = (
            _step(grouped, images), _step(members, images))
        torch.testing.assert_close(out_m, out_g, rtol=tol, atol=tol * float(out_g.abs().max()))
        scale = max(float(g.abs().max()) for g in grads_g)
        for (name, _), g, m in zip(grouped.named_parameters(), grads_g, grads_m, strict=True):
            torch.testing.assert_close(m, g, rtol=tol, atol=tol * scale, msg=name)
        for g, m in zip(bufs_g, bufs_m, strict=True):
            torch.testing.assert_close(m, g, rtol=tol, atol=tol)
    if batch_norm:
        assert int(members.norms[0].num_batches_tracked) == 2
        assert not torch.allclose(members.norms[0].running_mean, torch.zeros(1, dtype=dtype))


def test_members_strategy_equals_grouped_feature_map():
    torch.manual_seed(22)
    grouped = GroupedCNN(2, dropout=0.0, batch_norm=True, strategy="grouped").double().eval()
    members = copy.deepcopy(grouped)
    members.strategy = "members"
    images = torch.rand(2, 3, 3, 45, 155, dtype=torch.float64)
    fmap = members.feature_map(images)
    assert fmap.shape == (3, 2 * 64, 6, 20)
    torch.testing.assert_close(fmap, grouped.feature_map(images), rtol=1e-12, atol=1e-12)
    maps = members.member_maps(images)
    torch.testing.assert_close(torch.cat(maps, 1), fmap, rtol=0, atol=0)


def test_auto_strategy_runs_members_on_cpu_batches(monkeypatch):
    cnn = GroupedCNN(2, dropout=0.0)
    assert cnn.strategy == "auto" and set(STRATEGIES) == {"auto", "grouped", "members"}
    calls = []
    member_maps = cnn.member_maps
    monkeypatch.setattr(cnn, "member_maps", lambda images: calls.append(1) or member_maps(images))
    with torch.no_grad():
        cnn(torch.rand(2, MEMBER_MIN_BATCH - 1, 3, 45, 155))
        assert calls == []  # small batches: the grouped convolution
        cnn(torch.rand(2, MEMBER_MIN_BATCH, 3, 45, 155))
        assert calls == [1]
        cnn.strategy = "grouped"
        cnn(torch.rand(2, MEMBER_MIN_BATCH, 3, 45, 155))
        assert calls == [1]
        one = GroupedCNN(1, dropout=0.0, strategy="members")  # one CNN: one convolution
        monkeypatch.setattr(one, "member_maps", lambda images: calls.append(2))
        one(torch.rand(1, MEMBER_MIN_BATCH, 3, 45, 155))
        assert calls == [1]
    with pytest.raises(ValueError, match=r"strategy must be one of .*got 'loop'"):
        GroupedCNN(2, strategy="loop")


def test_members_strategy_dropout_draws_per_head():
    torch.manual_seed(23)
    cnn = GroupedCNN(2, dropout=0.5, strategy="members", pool="flatten").double().train()
    images = torch.rand(2, 8, 3, 45, 155, dtype=torch.float64)
    a, b = cnn(images), cnn(images)
    assert not torch.equal(a, b)  # fresh masks per call
    cnn.eval()
    grouped = copy.deepcopy(cnn)
    grouped.strategy = "grouped"
    torch.testing.assert_close(cnn(images), grouped(images), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("strategy", ["grouped", "members"])
@pytest.mark.parametrize("batch_norm", [True, False])
def test_in_place_relu_changes_nothing(strategy, batch_norm):
    """The CNN's in-place ReLU gives the features and gradients of an out-of-place one, bit
    for bit (the module is run once each way on copies)."""
    torch.manual_seed(25)
    cnn = GroupedCNN(2, dropout=0.0, batch_norm=batch_norm, image_shape=(21, 37),
                     strategy=strategy).train()
    assert cnn.act.inplace
    plain = copy.deepcopy(cnn)
    plain.act = nn.ReLU()
    images = torch.rand(2, MEMBER_MIN_BATCH, 3, 21, 37)
    (out_a, grads_a, bufs_a), (out_b, grads_b, bufs_b) = _step(cnn, images), _step(plain, images)
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=0)
    for a, b in zip(grads_a + bufs_a, grads_b + bufs_b, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
