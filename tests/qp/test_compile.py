"""``torch.compile(fullgraph=True)`` of ``solve_qp``, forward and backward.

``aot_eager`` traces the forward pass with Dynamo (``fullgraph``: any graph break fails the
test) and the backward pass with AOTAutograd, without generating code, so the test checks
that the whole call is one graph and that the graph computes the eager results. Under
compile every fallback (KKT re-selection, least-violation and interior-point solves, with all
their iterations) is in the graph, so tracing takes minutes on a 2-core CPU (~3 min per
method, measured beside other jobs): marked slow.
"""

import pytest
import torch

from abnet.qp import solve_qp

F64 = torch.float64


def _problem(method):
    gen = torch.Generator().manual_seed(5)
    m = 2 if method == "explicit" else 6
    A = torch.randn(32, m, 2, generator=gen, dtype=F64)
    b = torch.randn(32, m, generator=gen, dtype=F64).abs() + 0.1  # u = 0 is feasible
    b[:4] = -b[:4]  # with A[:4] = ±a below, the first four QPs are infeasible (relaxed)
    A[:4, 1] = -A[:4, 0]
    F = 3 * torch.randn(32, 2, generator=gen, dtype=F64)
    return F, A, b


def _loss(F, A, b, method):
    u, info = solve_qp(None, F, A, b, method=method, return_info=True)
    return (u * torch.arange(1.0, 3.0, dtype=F64)).sum(), info.feasible


@pytest.mark.slow
@pytest.mark.parametrize("method", ["explicit", "general"])
def test_solve_qp_compiles_fullgraph_forward_backward(method):
    dynamo = pytest.importorskip("torch._dynamo")
    F, A, b = _problem(method)
    leaves = [t.clone().requires_grad_() for t in (F, A, b)]
    expected, feasible = _loss(*leaves, method)
    grads = torch.autograd.grad(expected, leaves)
    assert not bool(feasible[:4].any()) and bool(feasible[4:].all())

    dynamo.reset()
    compiled = torch.compile(_loss, fullgraph=True, backend="aot_eager")
    leaves_c = [t.clone().requires_grad_() for t in (F, A, b)]
    value, feasible_c = compiled(*leaves_c, method)
    grads_c = torch.autograd.grad(value, leaves_c)
    assert torch.equal(feasible_c, feasible)
    assert torch.allclose(value, expected, rtol=1e-12, atol=1e-12)
    for g, g_c in zip(grads, grads_c, strict=True):
        assert torch.allclose(g_c, g, rtol=1e-10, atol=1e-12)
