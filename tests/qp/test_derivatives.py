"""Which derivatives ``solve_qp`` has, on every path: first derivatives in reverse mode.

Every other kind (a second derivative, forward-mode AD, a ``torch.func`` transform, a batched
gradient) raises one ``RuntimeError`` whose text is ``FIRST_DERIVATIVES_ONLY`` on every path:
the small-problem path through the C++ operator and through its Python node (``q = 2``
without ``return_info``), the general path with the compiled explicit method
(``return_info=True``), the interior point (``method="general"``), and both methods with
``ABNET_NATIVE=0`` (the tensor code); at ``q = 2`` and ``q = 3`` (which the small-problem path
does not take), on feasible QPs and on infeasible ones (the least-violation problem).
"""

import re

import pytest
import torch
from qp_problems import cbf_instances, infeasible_instances
from torch.autograd import forward_ad

from abnet.qp import _native, _op, solve_qp
from abnet.qp._check import FIRST_DERIVATIVES_ONLY

f64 = torch.float64
REFUSED = "^" + re.escape(FIRST_DERIVATIVES_ONLY) + "$"
OP_NODE = "torch::autograd::CppNode<abnet_qp::FastQP>"

# (code, solve_qp keywords): "operator" and "node" are the small-problem path where it applies
# (q = 2, feasible), else the general path with the C code; "tensor" sets ABNET_NATIVE=0.
PATHS = {
    "operator": ("operator", {}),
    "node": ("node", {}),
    "compiled explicit": ("node", {"return_info": True}),
    "compiled interior": ("node", {"method": "general"}),
    "tensor explicit": ("tensor", {}),
    "tensor interior": ("tensor", {"method": "general"}),
}


@pytest.fixture(params=list(PATHS))
def path(request, monkeypatch):
    """``solve(H, F, A, b) -> u`` along one path of :data:`PATHS`, and its name."""
    code, kwargs = PATHS[request.param]
    if code == "tensor":
        monkeypatch.setenv("ABNET_NATIVE", "0")
    elif _native.library() is None:
        pytest.skip("no C compiler")
    elif code == "operator" and _op.operator() is None:
        pytest.skip("no C++ compiler for the operator")
    elif code == "node":
        monkeypatch.setattr(_op, "operator", lambda build=True: None)

    def solve(H, F, A, b):
        out = solve_qp(H, F, A, b, **kwargs)
        return out[0] if kwargs.get("return_info") else out

    solve.name = request.param
    return solve


def problem(q, feasible=True):
    """A batch of three QPs with ``m = 3`` rows, constraints active (or an empty set)."""
    gen = torch.Generator().manual_seed(10 * q + feasible)
    return cbf_instances(3, 3, q, gen) if feasible else infeasible_instances(3, gen, q, m=3)


def leaves(*tensors):
    return [t.clone().requires_grad_() for t in tensors]


@pytest.mark.parametrize("q", [2, 3])
def test_each_path_is_the_one_named(path, q):
    # (the node that solve_qp's answer hangs on, so that the tests below cover each path)
    H, F, A, b = leaves(*problem(q))
    name = path(H, F, A, b).grad_fn.name()
    if q == 2 and path.name in ("operator", "node"):
        assert name == (OP_NODE if path.name == "operator" else "FastQPBackward")
    else:
        assert name not in (OP_NODE, "FastQPBackward")


@pytest.mark.parametrize("feasible", [True, False])
@pytest.mark.parametrize("q", [2, 3])
def test_a_create_graph_gradient_is_the_first_derivative(path, q, feasible):
    H, F, A, b = leaves(*problem(q, feasible))
    u = path(H, F, A, b)
    plain = torch.autograd.grad(u.pow(2).sum(), (H, F, A, b))
    u = path(H, F, A, b)
    graph = torch.autograd.grad(u.pow(2).sum(), (H, F, A, b), create_graph=True)
    for a, c in zip(plain, graph, strict=True):
        assert c.requires_grad
        torch.testing.assert_close(c.detach(), a, rtol=0, atol=0)


@pytest.mark.parametrize("wrt", range(4))
@pytest.mark.parametrize("feasible", [True, False])
@pytest.mark.parametrize("q", [2, 3])
def test_the_grad_of_a_create_graph_gradient_is_refused(path, q, feasible, wrt):
    # (it said "appears to not have been used in the graph")
    H, F, A, b = leaves(*problem(q, feasible))
    (g,) = torch.autograd.grad(path(H, F, A, b).pow(2).sum(), F, create_graph=True)
    with pytest.raises(RuntimeError, match=REFUSED):
        torch.autograd.grad(g.sum(), (H, F, A, b)[wrt])


@pytest.mark.parametrize("feasible", [True, False])
@pytest.mark.parametrize("q", [2, 3])
def test_hessian_is_refused(path, q, feasible):
    # (it was all zeros; central differences give 0.2 to 0.7 on the diagonal)
    H, F, A, b = problem(q, feasible)
    with pytest.raises(RuntimeError, match=REFUSED):
        torch.autograd.functional.hessian(lambda F: path(H, F, A, b).pow(2).sum(), F)


@pytest.mark.parametrize("q", [2, 3])
def test_gradgradcheck_is_refused(path, q):
    H, F, A, b = problem(q)
    F, b = leaves(F, b)
    with pytest.raises(RuntimeError, match=REFUSED):
        torch.autograd.gradgradcheck(lambda F, b: path(H, F, A, b), (F, b))


@pytest.mark.parametrize("wrt", range(4))
@pytest.mark.parametrize("q", [2, 3])
def test_forward_mode_is_refused(path, q, wrt):
    # (at q = 2 the tangent was None; elsewhere autograd.Function's NotImplementedError)
    args = list(problem(q))
    with forward_ad.dual_level():
        args[wrt] = forward_ad.make_dual(args[wrt], torch.ones_like(args[wrt]))
        with pytest.raises(RuntimeError, match=REFUSED):
            path(*args)


@pytest.mark.parametrize("q", [2, 3])
def test_plain_calls_inside_a_forward_mode_level_are_solved(path, q):
    H, F, A, b = problem(q)
    expected = path(H, F, A, b)
    with forward_ad.dual_level():
        torch.testing.assert_close(path(H, F, A, b), expected, rtol=1e-12, atol=1e-12)


TRANSFORMS = {
    "vmap": lambda f, F: torch.func.vmap(f)(F),
    "grad": lambda f, F: torch.func.grad(lambda F: f(F).pow(2).sum())(F[0]),
    "jacrev": lambda f, F: torch.func.jacrev(f)(F[0]),
    "jacfwd": lambda f, F: torch.func.jacfwd(f)(F[0]),
    "jvp": lambda f, F: torch.func.jvp(f, (F[0],), (F[0],)),
    "vjp": lambda f, F: torch.func.vjp(f, F[0]),
}


@pytest.mark.parametrize("transform", list(TRANSFORMS))
@pytest.mark.parametrize("q", [2, 3])
def test_torch_func_transforms_are_refused(path, q, transform):
    # (they said "Cannot access data pointer", or that autograd.Function needs setup_context)
    H, F, A, b = problem(q)
    with pytest.raises(RuntimeError, match=REFUSED):
        TRANSFORMS[transform](lambda F: path(H[0], F, A[0], b[0]), F)


@pytest.mark.parametrize("q", [2, 3])
def test_batched_gradients_are_refused(path, q):
    # (the compiled backward passes read no memory of a batched gradient; the tensor code
    # computed them)
    H, F, A, b = problem(q)
    with pytest.raises(RuntimeError, match=REFUSED):
        torch.autograd.functional.jacobian(lambda F: path(H, F, A, b), F, vectorize=True)
    F = F.clone().requires_grad_()
    u = path(H, F, A, b)
    with pytest.raises(RuntimeError, match=REFUSED):
        torch.autograd.grad(u, F, torch.eye(u.numel(), dtype=f64).view(-1, *u.shape),
                            is_grads_batched=True)


def test_the_operator_holds_the_text_of_the_python_paths():
    # (_op.cpp keeps its own copy of FIRST_DERIVATIVES_ONLY)
    source = _op.SOURCE.read_text()
    start = source.index("FIRST_DERIVATIVES_ONLY =")
    literal = source[start : source.index('";\n', start) + 1]
    assert "".join(re.findall(r'"((?:[^"\\]|\\.)*)"', literal)) == FIRST_DERIVATIVES_ONLY
