"""ControlAffineSystem, SafetyConstraint and ClassK: values and argument errors."""

from __future__ import annotations

import pytest
import torch

from abnet.cbf import CUBIC, LINEAR, ClassK, ControlAffineSystem, SafetyConstraint

from . import problems as P


def test_dynamics_matches_closed_form():
    sys = P.ROBOT2D.system
    x = torch.tensor([[1.0, 2.0, 0.5, 3.0], [0.0, 0.0, -1.0, 2.0]], dtype=torch.float64)
    u = torch.tensor([0.7, -0.2], dtype=torch.float64)  # broadcast over the batch
    expected = torch.stack(
        [
            x[:, 3] * torch.cos(x[:, 2]),
            x[:, 3] * torch.sin(x[:, 2]),
            torch.full((2,), 0.7, dtype=torch.float64),
            torch.full((2,), -0.2, dtype=torch.float64),
        ],
        -1,
    )
    torch.testing.assert_close(sys.dynamics(x, u), expected, rtol=0, atol=1e-15)


def test_driving_dynamics_control_columns():
    sys = P.DRIVING.system
    x = P.DRIVING.sample(3, torch.Generator().manual_seed(0))
    u = torch.tensor([[1.5, -0.25]], dtype=torch.float64)
    diff = sys.dynamics(x, u) - sys.dynamics(x, torch.zeros_like(u))
    torch.testing.assert_close(diff[:, 3], torch.full((3,), 1.5, dtype=torch.float64))
    torch.testing.assert_close(diff[:, 4], torch.full((3,), -0.25, dtype=torch.float64))
    assert diff[:, :3].abs().max() == 0


def test_system_errors():
    with pytest.raises(TypeError, match="f must be callable, received int"):
        ControlAffineSystem(1, P.robot_g, state_dim=4, control_dim=2)
    with pytest.raises(ValueError, match="state_dim must be a positive int, received 0"):
        ControlAffineSystem(P.robot_f, P.robot_g, state_dim=0, control_dim=2)
    with pytest.raises(ValueError, match="control_dim must be a positive int, received 2.0"):
        ControlAffineSystem(P.robot_f, P.robot_g, state_dim=4, control_dim=2.0)
    sys = P.ROBOT2D.system
    with pytest.raises(
        ValueError, match=r"x must be a tensor of shape \(\.\.\., 4\), received \(3,\)"
    ):
        sys.dynamics(torch.zeros(3), torch.zeros(2))
    with pytest.raises(
        ValueError, match=r"u must be a tensor of shape \(\.\.\., 2\), received \(3,\)"
    ):
        sys.dynamics(torch.zeros(4), torch.zeros(3))
    bad = ControlAffineSystem(lambda x: x[..., :3], P.robot_g, state_dim=4, control_dim=2)
    with pytest.raises(
        ValueError, match=r"f must map x of shape \(5, 4\) to \(5, 4\), received \(5, 3\)"
    ):
        bad.check(torch.zeros(5, 4))


def test_constraint_errors_and_call():
    con = SafetyConstraint(P.robot_b, relative_degree=2, name="obs")
    assert con(torch.tensor([32.0, 25.0, 0.0, 0.0])).item() == -36.0
    with pytest.raises(ValueError, match="relative_degree must be a positive int, received 0"):
        SafetyConstraint(P.robot_b, relative_degree=0)
    with pytest.raises(ValueError, match="relative_degree must be a positive int, received True"):
        SafetyConstraint(P.robot_b, relative_degree=True)
    with pytest.raises(TypeError, match="fn must be callable, received str"):
        SafetyConstraint("b")


def test_class_k_builtins_and_errors():
    s = torch.tensor([-2.0, 0.0, 3.0])
    assert LINEAR(s).tolist() == [-2.0, 0.0, 3.0]
    assert CUBIC(s).tolist() == [-8.0, 0.0, 27.0]
    with pytest.raises(TypeError, match="ClassK fn must be callable, received float"):
        ClassK(1.0)
