"""Constant lower-order penalties and their floor (fixed intermediate sets C_i)."""

from __future__ import annotations

import pytest
import torch
from nn_helpers import DT, observations

from abnet.cbf import lower_penalty_floor
from abnet.nn import ABNet, merge, tie_lower


def test_constant_lower_does_not_depend_on_the_observation(robot_hocbf, make_states):
    torch.manual_seed(0)
    model = ABNet(robot_hocbf, 5, hidden=(16, 8), heads=3, constant_lower=True, dtype=DT)
    x = make_states(6, seed=1)
    _, a = model(x, observations(6, seed=2), return_info=True)
    _, b = model(x, observations(6, seed=3), return_info=True)
    assert a.lower.shape == (6, 1, 1)
    torch.testing.assert_close(a.lower, b.lower, rtol=0, atol=0)
    assert torch.equal(a.lower, a.lower[:1].expand_as(a.lower))  # one value for the batch
    # 4 sigmoid(w + b) of the affine layer of the input 1
    branch = model.lower_branch
    raw = branch.weights[0][0, 0] + branch.biases[0][0, 0]
    torch.testing.assert_close(a.lower[0, 0], 4.0 * torch.sigmoid(raw))
    # it is learned: the loss reaches its parameters
    a.lower.sum().backward()
    assert branch.weights[0].grad is not None and branch.weights[0].grad.abs().sum() > 0
    assert sum(p.numel() for p in branch.parameters()) == 2  # J * M_low weights and biases


def test_observation_lower_still_depends_on_it(robot_hocbf, make_states):
    torch.manual_seed(0)
    model = ABNet(robot_hocbf, 5, hidden=(16, 8), heads=2, dtype=DT)
    x = make_states(4, seed=1)
    _, a = model(x, observations(4, seed=2), return_info=True)
    _, b = model(x, observations(4, seed=3), return_info=True)
    assert not torch.allclose(a.lower, b.lower)


@pytest.mark.parametrize("constant", [False, True])
def test_floor_is_added_to_the_lower_penalties_only(robot_hocbf, make_states, constant):
    torch.manual_seed(1)
    plain = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, constant_lower=constant, dtype=DT)
    torch.manual_seed(1)
    floored = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, constant_lower=constant,
                    lower_floor=1.5, dtype=DT)
    x, z = make_states(5, seed=4), observations(5, seed=5)
    _, a = plain(x, z, return_info=True)
    _, b = floored(x, z, return_info=True)
    torch.testing.assert_close(b.lower, a.lower + 1.5, rtol=0, atol=1e-15)
    torch.testing.assert_close(b.top, a.top, rtol=0, atol=0)
    assert (b.lower >= 1.5).all()


def test_per_constraint_floor_table(robot_hocbf, make_states):
    model = ABNet(robot_hocbf, 5, hidden=(8,), constant_lower=True, lower_floor=[[2.5]],
                  dtype=DT)
    assert model.lower_floor.tolist() == [[2.5]]
    _, info = model(make_states(3, seed=0), observations(3, seed=0), return_info=True)
    assert (info.lower >= 2.5).all()


def test_floor_from_initial_states_puts_them_inside_c1(robot_hocbf, make_states):
    """With the floor of lower_penalty_floor every initial state is inside C_1, so the
    certificate's psi check passes at any initial parameters; without it it does not."""
    x0 = make_states(64, seed=7)
    b = robot_hocbf.terms(x0, torch.zeros(64, 1, 1, dtype=DT)).psi_all[:, 0, 0]
    x0 = x0[b > 0]
    floor = lower_penalty_floor(robot_hocbf, x0)
    assert floor.item() > 1.0  # beyond what 1 sigmoid (penalty_scale=1) alone can reach
    for seed in range(3):
        torch.manual_seed(seed)
        with_floor = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, constant_lower=True,
                           lower_floor=floor, penalty_scale=1.0, dtype=DT)
        torch.manual_seed(seed)
        without = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, constant_lower=True,
                        penalty_scale=1.0, dtype=DT)
        z = observations(x0.shape[0], seed=seed)
        _, ok = with_floor(x0, z, return_info=True)
        _, bad = without(x0, z, return_info=True)
        assert (ok.certificate.psi[:, 0, 1] >= 0).all()
        assert (bad.certificate.psi[:, 0, 1] < 0).any()


def test_merge_and_tie_keep_the_options(robot_hocbf, make_states):
    torch.manual_seed(2)
    a = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, constant_lower=True, lower_floor=0.5,
              dtype=DT)
    b = ABNet(robot_hocbf, 5, hidden=(8,), heads=3, constant_lower=True, lower_floor=0.5,
              dtype=DT)
    merged = merge(a, b, tie="first")
    assert merged.constant_lower and merged.lower_floor.tolist() == [[0.5]]
    x, z = make_states(4, seed=1), observations(4, seed=2)
    _, ia = a(x, z, return_info=True)
    _, im = merged(x, z, return_info=True)
    torch.testing.assert_close(im.lower, ia.lower, rtol=0, atol=0)
    tied = tie_lower(ABNet(robot_hocbf, 5, hidden=(8,), heads=2, lower="per_head",
                           constant_lower=True, lower_floor=0.5, dtype=DT), tie="mean")
    assert tied.constant_lower and tied.lower_floor.tolist() == [[0.5]]
    other = ABNet(robot_hocbf, 5, hidden=(8,), heads=1, dtype=DT)
    with pytest.raises(ValueError, match="merge needs the same constant_lower"):
        merge(a, other, tie="first")
    floor2 = ABNet(robot_hocbf, 5, hidden=(8,), heads=1, constant_lower=True, dtype=DT)
    with pytest.raises(ValueError, match="merge needs the same lower_floor"):
        merge(a, floor2, tie="first")


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"constant_lower": 1}, TypeError, "constant_lower must be a bool"),
        ({"lower_floor": -0.1}, ValueError, "lower_floor must be nonnegative and finite"),
        ({"lower_floor": float("inf")}, ValueError, "nonnegative and finite"),
        ({"lower_floor": [[1.0, 2.0]]}, ValueError, r"shape \(J, M_low\) = \(1, 1\), got \(1, 2\)"),
        ({"lower_floor": True}, TypeError, "got a bool"),
        ({"lower_floor": "high"}, TypeError, "lower_floor must be a float"),
    ],
)
def test_bad_options(robot_hocbf, kwargs, error, match):
    with pytest.raises(error, match=match):
        ABNet(robot_hocbf, 5, hidden=(8,), **kwargs)
