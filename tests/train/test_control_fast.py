"""TrainedPolicy.control at batch 1 (one traced graph from the inputs to the QP data, the QP's
small-problem path, the stacked heads' few-row product) against the reference computation of
the same controls, and ABNet's own traced step (``ABNet.forward`` at batch 1) likewise.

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
    u_ref = _reference(trained, states, goals)
    u = _one_by_one(trained, states, goals)
    assert u.dtype == F64 and u.shape == u_ref.shape
    assert float((u - u_ref).abs().max()) <= 1e-12 * (1 + float(u_ref.abs().max()))
    assert [g for _, g in _plan_graphs(trained)], "the traced graph was not used"
    # the same bits as ABNet's traced step on the observations of the general path
    net = trained.policy.net
    assert torch.equal(u, _one_by_one(trained, states, goals, path="net"))
    assert [g for k, (_, g) in _graphs(net)], "ABNet's traced step was not used"
    # the returned controls filter something: some state has an active constraint
    _, info = trained.policy.net(*_inputs(trained, states, goals), return_info=True)
    assert bool(info.qp.active.any())


def _inputs(trained, states, goals):
    from abnet.train._control import _observation

    return _observation(trained, states, goals)


def _reference(trained, states, goals):
    """The batched general path with tracing off (eager autodiff, the QP's info path)."""
    hocbf = trained.policy.net.hocbf
    hocbf.trace = False
    try:
        return trained.control(states, goals, return_info=True)[0]
    finally:
        hocbf.trace = True


def _one_by_one(trained, states, goals, path="control"):
    """Each sample at batch 1, stacked: ``trained.control`` (``path="control"``) or the net
    itself on the observations (``"net"``, ABNet's traced step)."""
    if path == "control":
        return torch.cat([trained.control(states[i:i + 1], goals[i:i + 1])
                          for i in range(len(states))])
    x, z = _inputs(trained, states, goals)
    net = trained.policy.net
    with torch.no_grad():
        return torch.cat([net(x[i:i + 1], z[i:i + 1]) for i in range(len(x))])


def _graphs(net):
    return [(k, v) for k, v in net.__dict__.get("_traced_qp", {}).items() if k != "slots"]


def _plan_graphs(trained):
    """``[(key, graph)]`` of ``trained.control``'s batch-1 path."""
    plan = trained.__dict__.get("_control_plan")
    return [] if plan is None else [(k, v.graph) for k, v in plan.graphs.items()]


def _traced(trained, path):
    return _plan_graphs(trained) if path == "control" else _graphs(trained.policy.net)


@pytest.mark.parametrize("path", ["control", "net"])
def test_traced_step_reads_the_current_parameters(path):
    import copy

    trained, env = _trained("robot2d", "abnet", 5)
    states, goals = _states("robot2d", env, 6, torch.Generator().manual_seed(2))
    net = trained.policy.net

    before = _one_by_one(trained, states, goals, path)
    assert len(_traced(trained, path)) == 1
    with torch.no_grad():  # in place, as an optimiser step: the same graph reads them
        for p in net.parameters():
            p.mul_(1.5).add_(0.01)
    after = _one_by_one(trained, states, goals, path)
    assert len(_traced(trained, path)) == 1
    assert float((after - before).abs().max()) > 1e-6
    assert float((after - _reference(trained, states, goals)).abs().max()) <= 1e-12
    # a parameter replaced by another tensor: traced again for it
    net.trunk.weights[0] = torch.nn.Parameter(net.trunk.weights[0].detach() * 0.5)
    replaced = _one_by_one(trained, states, goals, path)
    assert len(_traced(trained, path)) == 2
    assert float((replaced - _reference(trained, states, goals)).abs().max()) <= 1e-12
    assert not _graphs(copy.deepcopy(net))  # (graphs are not copied: retraced on use)
    assert not _plan_graphs(copy.deepcopy(trained))


def test_batch1_control_reads_the_current_statistics_and_buffers():
    trained, env = _trained("robot2d", "abnet", 4)
    states, goals = _states("robot2d", env, 5, torch.Generator().manual_seed(8))
    before = _one_by_one(trained, states, goals)
    with torch.no_grad():  # in place: the same graph reads them
        trained.stats.mean.add_(0.5)
        trained.stats.std.mul_(2.0)
    moved = _one_by_one(trained, states, goals)
    assert len(_plan_graphs(trained)) == 1
    assert float((moved - before).abs().max()) > 1e-6
    assert float((moved - _reference(trained, states, goals)).abs().max()) <= 1e-12
    # other statistics: traced again for them
    trained.stats = NormStats(torch.zeros(5, dtype=F64), torch.ones(5, dtype=F64))
    other = _one_by_one(trained, states, goals)
    assert len(_plan_graphs(trained)) == 2
    assert float((other - _reference(trained, states, goals)).abs().max()) <= 1e-12
    # a buffer that was None set to a tensor (every head hides one feature): a new plan
    mask = torch.ones(4, 5, dtype=F64)
    mask[torch.arange(4), torch.arange(4)] = 0.0
    trained.policy.input_mask = mask
    masked = _one_by_one(trained, states, goals)
    assert len(_plan_graphs(trained)) == 1
    assert float((masked - other).abs().max()) > 1e-6
    x, z = _inputs(trained, states, goals)
    with torch.no_grad():
        expected = trained.policy.act(x, z).u  # (act masks the heads itself)
    assert float((masked - expected).abs().max()) <= 1e-12
    assert float((masked - _reference(trained, states, goals)).abs().max()) <= 1e-12


def test_batch1_control_follows_a_change_of_dtype_and_of_the_input_layout():
    trained, env = _trained("robot2d", "abnet", 3)
    states, goals = _states("robot2d", env, 4, torch.Generator().manual_seed(9))
    u64 = _one_by_one(trained, states, goals)
    trained.policy.float()  # (the same parameter objects, converted in place)
    u32 = _one_by_one(trained, states, goals)
    assert u32.dtype == torch.float32 and len(_plan_graphs(trained)) == 2
    assert torch.equal(u32, _one_by_one(trained, states, goals, path="net"))
    assert float((u32.double() - u64).abs().max()) < 1e-4
    # float32 inputs, and a goal column of a wider tensor (other strides): graphs of their own
    states32, wide = states.float(), torch.cat([goals, goals], 1)
    u = torch.cat([trained.control(states32[i:i + 1], wide[i:i + 1, :1])
                   for i in range(len(states))])
    assert len(_plan_graphs(trained)) == 3
    assert torch.equal(u, _one_by_one(trained, states32, wide[:, :1], path="net"))


@pytest.mark.parametrize("model,options", [("abnet", {"input_subsets": True}),
                                           ("abnet", {"learn_H": True}),
                                           ("abnet-sc", {}), ("abnet", {"constant_lower": True})])
def test_batch1_control_equals_the_reference_for_each_architecture(model, options):
    t = get_task("robot2d")
    env = t.make_env()
    torch.manual_seed(0)
    policy = build_policy(model, t.hocbf(env), env.obs_dim, hidden=(16,), heads=3,
                          options=options)
    trained = TrainedPolicy(policy.double().eval(), t, _trained("robot2d", "bnet", None)[0].stats,
                            {})
    states, goals = _states("robot2d", env, 12, torch.Generator().manual_seed(10))
    u = _one_by_one(trained, states, goals)
    assert [g for _, g in _plan_graphs(trained)], "the traced graph was not used"
    u_ref = _reference(trained, states, goals)
    assert float((u - u_ref).abs().max()) <= 1e-12 * (1 + float(u_ref.abs().max()))


def test_batch1_control_leaves_other_calls_to_the_general_path():
    trained, env = _trained("robot2d", "abnet", 3)
    states, goals = _states("robot2d", env, 4, torch.Generator().manual_seed(11))
    trained.control(states, goals)  # a batch
    trained.control(states[:1], goals[:1], return_info=True)  # the info record
    trained.policy.net.hocbf.trace = False  # an HOCBF not declared traceable
    trained.control(states[:1], goals[:1])
    assert not _plan_graphs(trained)
    trained.policy.net.hocbf.trace = True
    bad = states[:1].clone()
    bad[0, 2] = float("nan")
    with pytest.raises(ValueError, match=r"state must be finite: sample 0 is"):
        trained.control(bad, goals[:1])
    with pytest.raises(ValueError, match=r"goal must have shape \(B, 1\)"):
        trained.control(states[:1], goals[:1].expand(1, 2))
    # a state that needs a gradient: the same control, by the same graph
    x = states[:1].clone().requires_grad_()
    u = trained.control(x, goals[:1])
    assert not u.requires_grad and len(_plan_graphs(trained)) == 1
    assert torch.equal(u, trained.control(states[:1], goals[:1]))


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


@pytest.mark.parametrize("path", ["control", "net"])
def test_traced_step_follows_a_replaced_submodule(path):
    from abnet.nn import StackedMLP

    trained, env = _trained("robot2d", "abnet", 3)
    states, goals = _states("robot2d", env, 3, torch.Generator().manual_seed(6))
    net = trained.policy.net

    before = _one_by_one(trained, states, goals, path)
    old = net.trunk
    torch.manual_seed(7)
    net.trunk = StackedMLP(old.in_features, (32, 16), old.out_features, heads=old.heads,
                           dtype=F64)
    after = _one_by_one(trained, states, goals, path)
    reference = _reference(trained, states, goals)
    assert float((after - before).abs().max()) > 1e-6
    assert float((after - reference).abs().max()) <= 1e-12
    if path == "net":
        assert [key[6] for key, _ in _graphs(net)] == [1]  # (key[6]: generation; old dropped)
    else:
        assert len(_plan_graphs(trained)) == 1  # (a new plan: the old graphs dropped)
