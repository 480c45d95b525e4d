"""HOCBF(trace=True): the batch-1 terms through a traced graph against eager autodiff."""

import copy

import pytest
import torch

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint
from abnet.tasks import get_task

f64 = torch.float64


def _terms_tuple(t):
    return t.psi, t.lf, t.lg, t.alpha, t.psi_all


def _equal(a, b):
    return a.shape == b.shape and bool(((a == b) | (a.isnan() & b.isnan())).all())


@pytest.mark.parametrize("task", ["robot2d", "manipulator"])
@pytest.mark.parametrize("dtype", [torch.float32, f64])
def test_traced_terms_equal_eager_terms(task, dtype):
    env = get_task(task).make_env()
    hocbf = get_task(task).hocbf(env)
    assert hocbf.trace
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        x = (torch.randn(1, env.state_dim, generator=gen, dtype=f64) * 10).to(dtype)
        lower = torch.rand(1, hocbf.num_constraints, hocbf.num_lower, generator=gen,
                           dtype=f64).to(dtype) * 3
        with torch.no_grad():
            traced = hocbf.terms(x, lower)
            hocbf.trace = False
            eager = hocbf.terms(x, lower)
            hocbf.trace = True
        assert all(_equal(a, b) for a, b in zip(_terms_tuple(traced), _terms_tuple(eager),
                                                 strict=True))
    assert [v for v in hocbf._traced.values() if v is not None], "the graph was not used"


def test_trace_is_not_used_where_a_gradient_or_a_batch_is_wanted():
    env = get_task("robot2d").make_env()
    hocbf = get_task("robot2d").hocbf(env)
    x = torch.tensor([[30.0, 12.0, 0.3, 2.0]], dtype=f64, requires_grad=True)
    lower = torch.tensor([[[1.5]]], dtype=f64)
    terms = hocbf.terms(x, lower)
    assert terms.lf.requires_grad and not hocbf._traced
    (g,) = torch.autograd.grad(terms.lf.sum(), x)
    assert torch.isfinite(g).all()
    with torch.no_grad():
        hocbf.terms(x.detach().expand(3, 4), lower)
    assert not hocbf._traced
    with torch.no_grad():
        hocbf.terms(x.detach(), lower)
    assert len(hocbf._traced) == 1
    assert not copy.deepcopy(hocbf)._traced  # (graphs are not copied: retraced on use)


def test_data_dependent_constraint_is_refused_and_runs_eagerly():
    def f(x):
        return torch.stack([x[..., 1], torch.zeros_like(x[..., 0])], -1)

    def g(x):
        return torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(*x.shape[:-1], 2, 1)

    def b(x):  # a branch on a tensor value: a trace would keep one side only
        if float(x[..., 0].detach().sum()) > 0:
            return 1.0 - x[..., 0]
        return 2.0 - 2.0 * x[..., 0]

    system = ControlAffineSystem(f, g, state_dim=2, control_dim=1)
    hocbf = HOCBF(system, [SafetyConstraint(b, relative_degree=2)], trace=True,
                  probe=torch.rand(8, 2, dtype=f64) + 0.1)
    lower = torch.tensor([[[1.0]]], dtype=f64)
    with torch.no_grad():
        pos = hocbf.terms(torch.tensor([[0.5, 0.2]], dtype=f64), lower)
        neg = hocbf.terms(torch.tensor([[-0.5, 0.2]], dtype=f64), lower)
    assert list(hocbf._traced.values()) == [None]
    # psi_1 = grad b . f + p_1 b on each side of the branch (a trace would keep one side)
    assert float(pos.psi) == pytest.approx(-0.2 + 0.5)
    assert float(neg.psi) == pytest.approx(-0.4 + 3.0)


def test_trace_must_be_a_bool():
    env = get_task("robot2d").make_env()
    with pytest.raises(TypeError, match="trace"):
        HOCBF(env.system, env.constraints, trace=1)


def test_multiplications_by_ones_are_bypassed_exactly():
    from abnet.cbf import _trace

    def fn(x):
        y = x * torch.ones_like(x)  # (x * ones: bypassed)
        z = (y ** 0) * y  # (x ** 0 is ones for every x: bypassed)
        w = torch.ones(2, 3, dtype=x.dtype) * z  # broadcasts to (2, 3): kept
        return z, w

    x = torch.tensor([-0.0, float("nan"), 2.5, -3.0], dtype=f64)[:3]
    traced = _trace.trace_args(fn, (x,))
    assert traced is not None
    kinds = [n.kind() for n in traced.graph.nodes()]
    assert kinds.count("aten::mul") == 1 and "aten::pow" not in kinds
    z, w = traced(x)
    assert w.shape == (2, 3)
    for got in (z, w[0], w[1]):  # -0 stays -0, NaN stays NaN
        assert torch.equal(got.isnan(), x.isnan())
        assert torch.equal(torch.signbit(got), torch.signbit(x))
        assert torch.equal(got[~x.isnan()], x[~x.isnan()])


def test_constants_built_in_place_are_folded_and_later_inputs_read():
    from abnet.cbf import _trace

    def fn(x):
        g = torch.zeros(3, 2, dtype=x.dtype)  # a constant built in place, as autodiff's g(x)
        g[1, 0] = 1.0
        g[2, 1] = 2.0
        return (x @ g, x.expand(2, 3).view(2, 3))

    x = torch.tensor([[1.0, -2.0, 3.0]], dtype=f64)
    traced = _trace.trace_args(fn, (x,))
    assert traced is not None
    kinds = [n.kind() for n in traced.graph.nodes()]
    assert "aten::zeros" not in kinds and "aten::copy_" not in kinds
    assert "aten::view" not in kinds  # (a view that keeps shape and strides: bypassed)
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):  # other inputs than at tracing
        y = torch.randn(1, 3, generator=gen, dtype=f64)
        assert all(torch.equal(a, b) for a, b in zip(traced(y), fn(y), strict=True))


def test_a_constant_written_after_an_input_read_it_is_not_folded():
    from abnet.cbf import _trace

    def fn(x):
        c = torch.zeros(3, dtype=x.dtype)
        c[0] = 1.0
        y = x * c  # reads c = (1, 0, 0)
        c[1] = 5.0  # then c changes: folding c's final value into y would be wrong
        return (y + c,)

    traced = _trace.trace_args(fn, (torch.tensor([2.0, 3.0, 4.0], dtype=f64),))
    assert traced is not None
    gen = torch.Generator().manual_seed(2)
    for _ in range(3):
        y = torch.randn(3, generator=gen, dtype=f64)
        assert torch.equal(traced(y)[0], fn(y)[0])
    assert _trace._fold_constants(_graph_of(fn, y)) is None


def test_a_constant_output_is_not_folded():
    from abnet.cbf import _trace

    def fn(x):
        c = torch.zeros(2, dtype=x.dtype)
        c[0] = 1.0
        return (x + c, c)  # (a folded c would be the same tensor on every call)

    x = torch.tensor([2.0, 3.0], dtype=f64)
    assert _trace._fold_constants(_graph_of(fn, x)) is None
    traced = _trace.trace_args(fn, (x,))
    first, second = traced(x)[1], traced(x)[1]
    assert torch.equal(first, torch.tensor([1.0, 0.0], dtype=f64))
    first.add_(1.0)
    assert torch.equal(second, torch.tensor([1.0, 0.0], dtype=f64))


def _graph_of(fn, *args):
    from torch.fx.experimental.proxy_tensor import make_fx

    return make_fx(fn)(*args)
