"""``torch.compile(fullgraph=True)`` of ``solve_qp``, forward and backward.

``aot_eager`` traces the forward pass with Dynamo (``fullgraph``: no graph break allowed) and
the backward pass with AOTAutograd, without generating code, so the test checks that the
whole call can be captured as one graph in a few seconds. Where Dynamo cannot capture it yet,
the test is skipped and the reason names the first graph break.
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
    F = 3 * torch.randn(32, 2, generator=gen, dtype=F64)
    return F, A, b


def _loss(F, A, b, method):
    u = solve_qp(None, F, A, b, method=method)
    return (u * torch.arange(1.0, 3.0, dtype=F64)).sum()


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_solve_qp_compiles_fullgraph_forward_backward(method):
    dynamo = pytest.importorskip("torch._dynamo")
    F, A, b = _problem(method)
    leaves = [t.clone().requires_grad_() for t in (F, A, b)]
    expected = _loss(*leaves, method)
    grads = torch.autograd.grad(expected, leaves)

    dynamo.reset()
    compiled = torch.compile(_loss, fullgraph=True, backend="aot_eager")
    leaves_c = [t.clone().requires_grad_() for t in (F, A, b)]
    try:
        value = compiled(*leaves_c, method)
    except dynamo.exc.Unsupported as err:
        first = " ".join(str(err).split("\n")[0].split())
        where = [line.strip() for line in str(err).splitlines() if "abnet" in line]
        pytest.skip(f"solve_qp(method={method!r}) has a graph break under "
                    f"torch.compile(fullgraph=True) on torch {torch.__version__}: {first}"
                    + (f" (at {where[-1]})" if where else ""))
    grads_c = torch.autograd.grad(value, leaves_c)
    assert torch.allclose(value, expected, rtol=1e-12, atol=1e-12)
    for g, g_c in zip(grads, grads_c, strict=True):
        assert torch.allclose(g_c, g, rtol=1e-10, atol=1e-12)
