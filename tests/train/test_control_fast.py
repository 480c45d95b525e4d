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
    u = _one_by_one(trained, states, goals)
    assert u.dtype == F64 and u.shape == u_ref.shape
    assert float((u - u_ref).abs().max()) <= 1e-12 * (1 + float(u_ref.abs().max()))
    net = trained.policy.net
    assert [g for k, (_, g) in _graphs(net)], "the traced step was not used"
    # the returned controls filter something: some state has an active constraint
    _, info = trained.policy.net(*_inputs(trained, states, goals), return_info=True)
    assert bool(info.qp.active.any())


def _inputs(trained, states, goals):
    from abnet.train._control import _observation

    return _observation(trained, states, goals)


def _one_by_one(trained, states, goals):
    """``trained.control`` of each sample at batch 1 (the traced step), stacked."""
    return torch.cat([trained.control(states[i:i + 1], goals[i:i + 1])
                      for i in range(len(states))])


def _graphs(net):
    return [(k, v) for k, v in net.__dict__.get("_traced_qp", {}).items() if k != "slots"]


def test_traced_step_reads_the_current_parameters():
    import copy

    trained, env = _trained("robot2d", "abnet", 5)
    states, goals = _states("robot2d", env, 6, torch.Generator().manual_seed(2))
    net = trained.policy.net

    def reference():
        hocbf = net.hocbf
        hocbf.trace = False
        try:
            return trained.control(states, goals, return_info=True)[0]
        finally:
            hocbf.trace = True

    before = _one_by_one(trained, states, goals)
    assert len(_graphs(net)) == 1
    with torch.no_grad():  # in place, as an optimiser step: the same graph reads them
        for p in net.parameters():
            p.mul_(1.5).add_(0.01)
    after = _one_by_one(trained, states, goals)
    assert len(_graphs(net)) == 1
    assert float((after - before).abs().max()) > 1e-6
    assert float((after - reference()).abs().max()) <= 1e-12
    # a parameter replaced by another tensor: traced again for it
    net.trunk.weights[0] = torch.nn.Parameter(net.trunk.weights[0].detach() * 0.5)
    replaced = _one_by_one(trained, states, goals)
    assert len(_graphs(net)) == 2
    assert float((replaced - reference()).abs().max()) <= 1e-12
    assert not _graphs(copy.deepcopy(net))  # (graphs are not copied: retraced on use)


def test_traced_step_is_not_used_with_gradients_or_a_batch():
    trained, env = _trained("robot2d", "abnet", 3)
    states, goals = _states("robot2d", env, 4, torch.Generator().manual_seed(3))
    x, z = _inputs(trained, states, goals)
    net = trained.policy.net
    u = net(x[:1], z[:1])  # gradients on: eager, differentiable in the parameters
    assert u.requires_grad and not _graphs(net)
    with torch.no_grad():
        net(x, z)  # a batch of 4: eager
    assert not _graphs(net)


@pytest.mark.parametrize("options", [{"learn_H": True}, {"lower": "per_head"},
                                     {"constant_lower": True}, {"dropout": 0.2}])
def test_traced_step_equals_eager_forward_for_each_architecture(options):
    from abnet.nn import ABNet

    task = get_task("robot2d")
    hocbf = task.hocbf(task.make_env())
    torch.manual_seed(0)
    net = ABNet(hocbf, 5, heads=3, hidden=(16,), dtype=F64, **options).eval()
    gen = torch.Generator().manual_seed(4)
    x = torch.tensor([[38.0, 12.0, 0.1, 2.0]], dtype=F64)
    for _ in range(4):
        z = torch.randn(1, 5, generator=gen, dtype=F64)
        with torch.no_grad():
            u = net(x, z)
            hocbf.trace = False
            ref = net(x, z)
            hocbf.trace = True
        assert torch.equal(u, ref)
    assert [g for _, (_, g) in _graphs(net)], "the traced step was not used"
    if options.get("dropout"):  # training mode draws masks: refused, runs eagerly
        net.train()
        with torch.no_grad():
            net(x, z)
        assert [g for key, (_, g) in _graphs(net) if key[5]] == [None]  # (key[5]: training)


def test_traced_step_follows_a_replaced_submodule():
    from abnet.nn import StackedMLP

    trained, env = _trained("robot2d", "abnet", 3)
    states, goals = _states("robot2d", env, 3, torch.Generator().manual_seed(6))
    net = trained.policy.net

    before = _one_by_one(trained, states, goals)
    old = net.trunk
    torch.manual_seed(7)
    net.trunk = StackedMLP(old.in_features, (32, 16), old.out_features, heads=old.heads,
                           dtype=F64)
    after = _one_by_one(trained, states, goals)
    net.hocbf.trace = False
    try:
        reference = trained.control(states, goals, return_info=True)[0]
    finally:
        net.hocbf.trace = True
    assert float((after - before).abs().max()) > 1e-6
    assert float((after - reference).abs().max()) <= 1e-12
    assert [key[6] for key, _ in _graphs(net)] == [1]  # (key[6]: generation; old ones dropped)
