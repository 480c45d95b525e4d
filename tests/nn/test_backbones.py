"""The vision backbones of abnet.nn against torch's own layers (Appendix B.3 sizes)."""

import pytest
import torch
from torch import nn

from abnet.nn import CNN_LAYERS, GroupedCNN, StackedLSTM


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
