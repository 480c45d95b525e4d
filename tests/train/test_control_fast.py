"""TrainedPolicy.control at batch 1 (traced HOCBF terms, the QP's small-problem path, the
stacked heads' few-row product) against the reference computation of the same controls.

The reference is the batched call with ``return_info=True`` and tracing off: eager reverse-mode
autodiff, the general QP path with its info record and certificate, the heads' shared-input
einsum. Both in float64; every batch-1 control must equal its row of the batch to 1e-12.
"""

import pytest
import torch

from abnet.data import NormStats
from abnet.models import build_policy
from abnet.tasks import get_task
from abnet.train import TrainedPolicy

F64 = torch.float64


def _trained(task, model, heads):
    t = get_task(task)
    env = t.make_env()
    torch.manual_seed(0)
    policy = build_policy(model, t.hocbf(env), env.obs_dim, hidden=(32, 16), heads=heads)
    if task == "robot2d":
        stats = NormStats(torch.tensor([40.0, 15, 0, 3, 0], dtype=F64),
                          torch.tensor([15.0, 6, 2, 2, 6], dtype=F64))
    else:
        stats = NormStats(torch.zeros(env.obs_dim, dtype=F64), torch.ones(env.obs_dim, dtype=F64))
    return TrainedPolicy(policy.double().eval(), t, stats, {}), env


def _states(task, env, n, gen):
    if task == "robot2d":  # around the obstacle (40, 15, r = 6): constraints often active
        x = torch.stack([40 + 12 * torch.rand(n, generator=gen, dtype=F64) - 6,
                         15 + 12 * torch.rand(n, generator=gen, dtype=F64) - 6,
                         6 * torch.rand(n, generator=gen, dtype=F64) - 3,
                         4 * torch.rand(n, generator=gen, dtype=F64)], -1)
        return x, 20 * torch.rand(n, 1, generator=gen, dtype=F64) - 10
    x = 4 * torch.rand(n, env.state_dim, generator=gen, dtype=F64) - 2
    return x, 10 * torch.rand(n, env.goal_dim, generator=gen, dtype=F64) - 5


@pytest.mark.parametrize("task,model,heads", [("robot2d", "abnet", 10), ("robot2d", "bnet", None),
                                              ("manipulator", "abnet", 4)])
def test_batch1_control_equals_the_reference(task, model, heads):
    trained, env = _trained(task, model, heads)
    states, goals = _states(task, env, 40, torch.Generator().manual_seed(1))
    hocbf = trained.policy.net.hocbf
    hocbf.trace = False
    u_ref, _ = trained.control(states, goals, return_info=True)
    hocbf.trace = True
    u = torch.cat([trained.control(states[i:i + 1], goals[i:i + 1]) for i in range(40)])
    assert u.dtype == F64 and u.shape == u_ref.shape
    assert float((u - u_ref).abs().max()) <= 1e-12 * (1 + float(u_ref.abs().max()))
    assert [g for g in hocbf._traced.values() if g is not None], "the traced terms were not used"
    # the returned controls filter something: some state has an active constraint
    _, info = trained.policy.net(*_inputs(trained, states, goals), return_info=True)
    assert bool(info.qp.active.any())


def _inputs(trained, states, goals):
    from abnet.train._control import _observation

    return _observation(trained, states, goals)
