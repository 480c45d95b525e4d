from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn

from abnet.nn import StackedMLP

HIDDEN = (7, 5)


def independent_mlps(mlp: StackedMLP) -> list[nn.Sequential]:
    """h separate nn.Linear MLPs holding copies of the stacked weights."""
    seqs = []
    for k in range(mlp.heads):
        layers: list[nn.Module] = []
        for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases, strict=True)):
            lin = nn.Linear(w.shape[1], w.shape[2], dtype=w.dtype)
            with torch.no_grad():
                lin.weight.copy_(w[k].T)
                lin.bias.copy_(b[k, 0])
            layers.append(lin)
            if i < len(mlp.weights) - 1:
                layers.append(nn.ReLU())
        seqs.append(nn.Sequential(*layers))
    return seqs


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_and_dtypes(dtype):
    mlp = StackedMLP(4, HIDDEN, 3, heads=6, dtype=dtype)
    assert [tuple(w.shape) for w in mlp.weights] == [(6, 4, 7), (6, 7, 5), (6, 5, 3)]
    assert [tuple(b.shape) for b in mlp.biases] == [(6, 1, 7), (6, 1, 5), (6, 1, 3)]
    for z in (torch.randn(9, 4, dtype=dtype), torch.randn(6, 9, 4, dtype=dtype)):
        out = mlp(z)
        assert out.shape == (6, 9, 3)
        assert out.dtype == dtype


def test_no_hidden_layer_is_affine():
    mlp = StackedMLP(3, (), 2, heads=2, dtype=torch.float64)
    z = torch.randn(5, 3, dtype=torch.float64)
    expected = z @ mlp.weights[0] + mlp.biases[0]
    torch.testing.assert_close(mlp(z), expected, rtol=0, atol=1e-14)


def test_equals_independent_linear_mlps_shared_input():
    torch.manual_seed(0)
    mlp = StackedMLP(4, HIDDEN, 3, heads=5, dtype=torch.float64)
    z = torch.randn(11, 4, dtype=torch.float64)
    out = mlp(z)
    for k, seq in enumerate(independent_mlps(mlp)):
        torch.testing.assert_close(out[k], seq(z), rtol=0, atol=1e-12)


def test_per_head_inputs_route_to_their_head():
    torch.manual_seed(1)
    mlp = StackedMLP(4, HIDDEN, 3, heads=3, dtype=torch.float64)
    z = torch.randn(3, 8, 4, dtype=torch.float64)
    out = mlp(z)
    seqs = independent_mlps(mlp)
    for k in range(3):
        torch.testing.assert_close(out[k], seqs[k](z[k]), rtol=0, atol=1e-12)
    # changing head 2's observation changes head 2 only
    z2 = z.clone()
    z2[2] += 1.0
    out2 = mlp(z2)
    torch.testing.assert_close(out2[:2], out[:2], rtol=0, atol=0)
    assert (out2[2] - out[2]).abs().max() > 1e-3


def test_init_matches_linear_bounds_and_is_seeded():
    torch.manual_seed(3)
    a = StackedMLP(16, (32,), 4, heads=50)
    torch.manual_seed(3)
    b = StackedMLP(16, (32,), 4, heads=50)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    for w, bias in zip(a.weights, a.biases, strict=True):
        bound = 1 / math.sqrt(w.shape[1])
        assert w.abs().max() <= bound and bias.abs().max() <= bound
        # uniform on [-bound, bound]: std bound / sqrt(3); the 50 heads differ
        assert abs(w.std().item() - bound / math.sqrt(3)) < 0.05 * bound
        assert not torch.equal(w[0], w[1])
    # same std as nn.Linear's default init
    lin = nn.Linear(16, 32)
    assert abs(lin.weight.std().item() - a.weights[0].std().item()) < 0.03


def test_gradients_reach_every_head():
    mlp = StackedMLP(3, (4,), 2, heads=3, dtype=torch.float64)
    mlp(torch.randn(5, 3, dtype=torch.float64)).square().sum().backward()
    for p in mlp.parameters():
        assert p.grad is not None
        assert (p.grad.flatten(1).abs().sum(1) > 0).all()


@pytest.mark.parametrize("shared", [True, False])
def test_in_place_relu_gives_the_out_of_place_values_and_gradients(shared):
    torch.manual_seed(4)
    mlp = StackedMLP(4, HIDDEN, 3, heads=3, dtype=torch.float64)
    assert mlp.act.inplace
    reference = copy.deepcopy(mlp)
    reference.act.inplace = False
    z = torch.randn(*(() if shared else (3,)), 8, 4, dtype=torch.float64, requires_grad=True)
    z_before = z.detach().clone()
    grads = []
    for model in (mlp, reference):
        out = model(z)
        grads.append((out, *torch.autograd.grad(out.sin().sum(), (z, *model.parameters()))))
    assert torch.equal(z.detach(), z_before)  # the input is not overwritten
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)


def test_dropout_only_in_training():
    mlp = StackedMLP(3, (64,), 2, heads=2, dropout=0.5, dtype=torch.float64)
    z = torch.randn(10, 3, dtype=torch.float64)
    mlp.eval()
    torch.testing.assert_close(mlp(z), mlp(z), rtol=0, atol=0)
    mlp.train()
    assert not torch.equal(mlp(z), mlp(z))


def test_stack_concatenates_and_selects_heads():
    torch.manual_seed(4)
    a = StackedMLP(3, (4,), 2, heads=2, dtype=torch.float64)
    b = StackedMLP(3, (4,), 2, heads=3, dtype=torch.float64)
    z = torch.randn(6, 3, dtype=torch.float64)
    s = StackedMLP.stack([a, b])
    assert s.heads == 5
    torch.testing.assert_close(s(z), torch.cat([a(z), b(z)]), rtol=0, atol=0)
    sel = StackedMLP.stack([a, b], index=[4, 0])
    torch.testing.assert_close(sel(z), torch.stack([b(z)[2], a(z)[0]]), rtol=0, atol=0)
    # copies: changing the stack does not touch a
    with torch.no_grad():
        s.weights[0].zero_()
    assert a.weights[0].abs().sum() > 0


def test_stack_does_not_advance_rng():
    a = StackedMLP(3, (4,), 2, heads=2)
    torch.manual_seed(5)
    StackedMLP.stack([a, a])
    after = torch.rand(1)
    torch.manual_seed(5)
    assert torch.equal(after, torch.rand(1))


def test_errors():
    mlp = StackedMLP(4, (5,), 3, heads=2)
    msg = r"z must have shape \(B, 4\) or \(2, B, 4\), got \(3, 5\)$"
    with pytest.raises(ValueError, match=msg):
        mlp(torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r"or \(2, B, 4\), got \(3, 6, 4\)"):
        mlp(torch.zeros(3, 6, 4))
    with pytest.raises(ValueError, match="heads must be a positive int, got 0"):
        StackedMLP(4, (5,), 3, heads=0)
    with pytest.raises(ValueError, match="hidden must be a sequence of positive ints"):
        StackedMLP(4, (5, 0), 3, heads=1)
    with pytest.raises(ValueError, match=r"dropout must be in \[0, 1\), got 1.0"):
        StackedMLP(4, (5,), 3, heads=1, dropout=1.0)
    with pytest.raises(ValueError, match="mlps must hold at least one"):
        StackedMLP.stack([])
    with pytest.raises(ValueError, match="identical layer sizes"):
        StackedMLP.stack([mlp, StackedMLP(4, (6,), 3, heads=1)])
