"""``torch.compile(fullgraph=True)`` of one ABNet training step, forward and backward.

The compiled function is the loss of a training step: ABNet forward (``return_info=False``)
on the 2D robot (unicycle, circular obstacle, relative degree 2) and the MSE against a
target. ``aot_eager`` traces the forward pass with Dynamo (``fullgraph``: any graph break
fails the test) and the backward pass with AOTAutograd without generating code, so the test
checks that the step is one graph and that the graph computes the eager loss and gradients.

The HOCBF uses ``autodiff="forward"`` (nested ``torch.func.jvp``), which Dynamo traces. The
default ``autodiff="reverse"`` does not trace: it takes ``torch.autograd.grad`` of
``create_graph=True`` with respect to a state copy made inside the step (the data ``x`` does
not require grad), which Dynamo does not support, and it asks
``torch.is_inference_mode_enabled()`` / ``Tensor.is_inference()``, which break the graph.
Both modes compute the same terms (``tests/cbf``), so the compiled step with forward mode is
the same model. Tracing the QP fallbacks takes minutes on a 2-core CPU: marked slow.
"""

from __future__ import annotations

import pytest
import torch
from nn_helpers import DT, OBSTACLE, observations, robot_states, scramble

from abnet.cbf import HOCBF
from abnet.nn import ABNet

BATCH, HEADS = 16, 3


def _model(robot: HOCBF) -> ABNet:
    hocbf = HOCBF(robot.system, robot.constraints, autodiff="forward")
    torch.manual_seed(0)
    model = ABNet(hocbf, 5, hidden=(16, 16), heads=HEADS, dtype=DT)
    return scramble(model, seed=1)  # large head outputs: constraints often active


def _batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = robot_states(BATCH, seed=2)
    x0, y0, r = OBSTACLE
    # the first four states sit just outside the obstacle, heading into it at speed 2
    ang = torch.tensor([0.0, 1.5, 3.0, 4.5], dtype=DT)
    x[:4, 0] = x0 + (r + 0.05) * torch.cos(ang)
    x[:4, 1] = y0 + (r + 0.05) * torch.sin(ang)
    x[:4, 2] = ang + torch.pi
    x[:4, 3] = 2.0
    z = observations(BATCH, seed=3)
    target = torch.randn(BATCH, 2, generator=torch.Generator().manual_seed(4), dtype=DT)
    return x, z, target


@pytest.mark.slow
def test_abnet_training_step_compiles_fullgraph_forward_backward(robot_hocbf):
    dynamo = pytest.importorskip("torch._dynamo")
    model = _model(robot_hocbf)
    x, z, target = _batch()
    params = list(model.parameters())

    def step_loss(x, z, target):
        return torch.nn.functional.mse_loss(model(x, z), target)

    _, info = model(x, z, return_info=True)
    active = info.qp.active[..., 0]  # (h, B): the obstacle row binds at u_k
    assert bool(active[:, :4].any(0).all()), "the states heading into the obstacle must bind"
    assert int(active.sum()) < active.numel(), "some QPs must leave u_ref unchanged"
    expected = step_loss(x, z, target)
    grads = torch.autograd.grad(expected, params)

    dynamo.reset()
    compiled = torch.compile(step_loss, fullgraph=True, backend="aot_eager")
    value = compiled(x, z, target)
    grads_c = torch.autograd.grad(value, params)
    assert torch.allclose(value, expected, rtol=1e-12, atol=1e-12)
    for p, g, g_c in zip(params, grads, grads_c, strict=True):
        assert g.abs().max() > 0, f"no gradient reaches a parameter of shape {tuple(p.shape)}"
        assert torch.allclose(g_c, g, rtol=1e-10, atol=1e-12)
