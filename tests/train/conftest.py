import pytest
import torch

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint
from abnet.train._loop import Split


def _f(x):
    return torch.stack([x[..., 1], torch.zeros_like(x[..., 0])], -1)


def _g(x):
    return torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(*x.shape[:-1], 2, 1)


@pytest.fixture(scope="session")
def toy_hocbf():
    """Double integrator (position, velocity) with a wall at position 1 (relative degree 2)."""
    system = ControlAffineSystem(_f, _g, state_dim=2, control_dim=1)
    wall = SafetyConstraint(lambda x: 1.0 - x[..., 0], name="wall")
    return HOCBF(system, [wall], u_min=-3.0, u_max=3.0)


@pytest.fixture(scope="session")
def toy_split():
    gen = torch.Generator().manual_seed(123)
    x = torch.rand(48, 2, generator=gen) * torch.tensor([1.5, 2.0]) - torch.tensor([1.0, 1.0])
    u = (-0.8 * x[:, :1] - 0.5 * x[:, 1:]).clamp(-3, 3)
    return Split(x=x, z=x.clone(), u=u)
