"""Bad input to solve_qp: every case is a clear error naming the argument, or a correct result."""

import numpy as np
import pytest
import torch

from abnet._errors import InfeasibleQPError
from abnet.qp import solve_qp

f64 = torch.float64


def good(dtype=f64):
    """A valid QP: u* = (0.5, 0.5) (row 2 binds), H = I given explicitly."""
    H = torch.eye(2, dtype=dtype)
    F = torch.tensor([-1.0, -1.0], dtype=dtype)
    A = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=dtype)
    b = torch.tensor([1.0, 1.0, 1.0], dtype=dtype)
    return {"H": H, "F": F, "A": A, "b": b}


def with_(**changes):
    args = good()
    args.update(changes)
    return args


def nan_at(name, index):
    t = good()[name].clone()
    t.view(-1)[index] = float("nan")
    return with_(**{name: t})


ERRORS = {
    "F is a list": (
        with_(F=[-1.0, -1.0]), {}, TypeError, r"F must be a torch\.Tensor, received list"
    ),
    "A is a numpy array": (
        with_(A=np.ones((3, 2))), {}, TypeError, r"A must be a torch\.Tensor, received ndarray"
    ),
    "integer b": (
        with_(b=torch.ones(3, dtype=torch.int64)), {}, TypeError,
        r"b must have dtype torch\.float32 or torch\.float64, received torch\.int64",
    ),
    "float16 F": (
        with_(F=torch.ones(2, dtype=torch.float16)), {}, TypeError,
        r"F must have dtype torch\.float32 or torch\.float64, received torch\.float16",
    ),
    "complex H": (
        with_(H=torch.eye(2, dtype=torch.complex128)), {}, TypeError,
        r"H must have dtype .* received torch\.complex128",
    ),
    "mixed dtypes": (
        with_(b=torch.ones(3)), {}, TypeError,
        r"H, F, A, b must share one dtype, received .* b: torch\.float32",
    ),
    "H not square for q": (
        with_(H=torch.eye(3, dtype=f64)), {}, ValueError,
        r"H must have shape \(\.\.\., q, q\) with q = F\.shape\[-1\] = 2, "
        r"received H\.shape = \(3, 3\)",
    ),
    "A columns differ from q": (
        with_(A=torch.ones(3, 3, dtype=f64)), {}, ValueError,
        r"A must have shape \(\.\.\., m, q\) with q = F\.shape\[-1\] = 2",
    ),
    "b rows differ from m": (
        with_(b=torch.ones(4, dtype=f64)), {}, ValueError,
        r"b must have shape \(\.\.\., m\) with m = A\.shape\[-2\] = 3, received b\.shape = \(4,\)",
    ),
    "A is a vector": (
        with_(A=torch.ones(2, dtype=f64)), {}, ValueError,
        r"A must have shape \(\.\.\., m, q\) \(at least 2 dimensions\), received shape \(2,\)",
    ),
    "F is a scalar": (
        with_(F=torch.tensor(1.0, dtype=f64)), {}, ValueError,
        r"F must have shape \(\.\.\., q\) \(at least 1 dimensions\), received shape \(\)",
    ),
    "q = 0": (
        {"H": None, "F": torch.zeros(0, dtype=f64), "A": torch.zeros(3, 0, dtype=f64),
         "b": torch.ones(3, dtype=f64)},
        {}, ValueError, r"F must have shape \(\.\.\., q\) with q >= 1",
    ),
    "leading dims do not broadcast": (
        with_(F=torch.ones(5, 2, dtype=f64), b=torch.ones(4, 3, dtype=f64)), {}, ValueError,
        r"leading dimensions of H, F, A, b do not broadcast",
    ),
    "NaN in H": (
        nan_at("H", 3), {}, ValueError, r"H must be finite, received a tensor containing NaN"
    ),
    "NaN in F": (nan_at("F", 0), {}, ValueError, r"F must be finite"),
    "inf in A": (
        with_(A=torch.tensor([[1.0, 0.0], [0.0, float("inf")], [1.0, 1.0]], dtype=f64)), {},
        ValueError, r"A must be finite",
    ),
    "-inf in b": (
        with_(b=torch.tensor([1.0, -float("inf"), 1.0], dtype=f64)), {}, ValueError,
        r"b must be finite",
    ),
    "H indefinite": (
        with_(H=torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=f64)), {}, ValueError,
        r"H must be positive definite, received a matrix that is not at leading index \(\)",
    ),
    "H singular (semidefinite)": (
        with_(H=torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=f64)), {}, ValueError,
        r"H must be positive definite",
    ),
    "H not symmetric": (
        with_(H=torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=f64)), {}, ValueError,
        r"H must be symmetric: received max\|H - H\^T\| = 0\.5",
    ),
    "method misspelt": (
        good(), {"method": "Explicit"}, ValueError,
        r"method must be one of 'auto', 'explicit', 'general', received 'Explicit'",
    ),
    "method not a string": (
        good(), {"method": 2}, ValueError, r"method must be one of .*, received 2"
    ),
    "on_infeasible unknown": (
        good(), {"on_infeasible": "clip"}, ValueError,
        r"on_infeasible must be one of 'relax', 'raise', received 'clip'",
    ),
    "explicit enumeration too large": (
        {"H": None, "F": torch.zeros(4, dtype=f64), "A": torch.randn(80, 4, dtype=f64),
         "b": torch.ones(80, dtype=f64)},
        {"method": "explicit"}, ValueError, r"method='explicit' enumerates \d+ active sets",
    ),
    "devices mixed": (
        with_(b=torch.ones(3, dtype=f64, device="meta")), {}, ValueError,
        r"H, F, A, b must be on one device, received .* b: meta",
    ),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_clear_error(case):
    args, kwargs, exc, match = ERRORS[case]
    with pytest.raises(exc, match=match):
        solve_qp(args["H"], args["F"], args["A"], args["b"], **kwargs)


# ---------------------------------------------------------------- correct results


@pytest.mark.parametrize("method", ["auto", "explicit", "general"])
def test_empty_batch(method):
    u, info = solve_qp(
        None, torch.zeros(0, 2), torch.zeros(0, 3, 2), torch.zeros(0, 3), method=method,
        return_info=True,
    )
    assert u.shape == (0, 2) and info.feasible.shape == (0,) and info.active.shape == (0, 3)


@pytest.mark.parametrize("method", ["auto", "explicit", "general"])
@pytest.mark.parametrize("return_info", [False, True])
def test_empty_batch_with_H_and_gradients(method, return_info):
    # (an H of batch 0 ended in torch's "amax(): Expected reduction dim" in the value checks)
    H = torch.eye(2, dtype=f64).expand(0, 2, 2).clone().requires_grad_()
    F = torch.zeros(0, 2, dtype=f64, requires_grad=True)
    out = solve_qp(H, F, torch.ones(0, 3, 2, dtype=f64), torch.ones(0, 3, dtype=f64),
                   method=method, return_info=return_info)
    u = out[0] if return_info else out
    assert u.shape == (0, 2) and u.dtype == f64
    u.sum().backward()
    assert F.grad.shape == (0, 2) and H.grad.shape == (0, 2, 2)
    u = solve_qp(H, F, torch.ones(4, 0, 3, 2, dtype=f64), torch.ones(1, 3, dtype=f64))
    assert u.shape == (4, 0, 2)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_no_rows(method):
    H, F = good()["H"] * 2, good()["F"]
    u = solve_qp(H, F, torch.zeros(0, 2, dtype=f64), torch.zeros(0, dtype=f64), method=method)
    torch.testing.assert_close(u, torch.tensor([0.5, 0.5], dtype=f64), atol=1e-12, rtol=0)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_zero_rows_with_nonnegative_bounds_are_ignored(method):
    A = torch.zeros(3, 2, dtype=f64)
    b = torch.tensor([0.0, 1.0, 0.0], dtype=f64)
    u, info = solve_qp(None, torch.tensor([-2.0, 3.0], dtype=f64), A, b, method=method,
                       return_info=True)
    torch.testing.assert_close(u, torch.tensor([2.0, -3.0], dtype=f64), atol=1e-9, rtol=0)
    assert bool(info.feasible)


@pytest.mark.parametrize("method", ["explicit", "general"])
def test_zero_row_with_negative_bound_raises_with_indices(method):
    A = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]] * 3, dtype=f64)
    b = torch.tensor([[1.0, 1.0], [1.0, -1e-9], [1.0, 1.0]], dtype=f64)
    with pytest.raises(InfeasibleQPError, match=r"1 infeasible QP\(s\) at batch indices \(1,\)"):
        solve_qp(None, torch.zeros(3, 2, dtype=f64), A, b, method=method, on_infeasible="raise")


@pytest.mark.parametrize("dtype", [torch.float32, f64])
def test_huge_entries_are_solved(dtype):
    # 1e300 (float64) / 3e38 (float32): squares overflow; the answer is that of the unit rows
    big = 1e300 if dtype == f64 else 3e38
    args = good(dtype)
    A = args["A"].clone()
    A[2] *= big
    b = args["b"].clone()
    b[2] *= big
    u, info = solve_qp(args["H"], args["F"], A, b, return_info=True)
    assert bool(info.feasible)
    torch.testing.assert_close(u, torch.tensor([0.5, 0.5], dtype=dtype), atol=1e-6, rtol=0)


def test_identity_hessian_as_none_equals_explicit_eye():
    args = good()
    u_none = solve_qp(None, args["F"], args["A"], args["b"])
    u_eye = solve_qp(args["H"], args["F"], args["A"], args["b"])
    torch.testing.assert_close(u_none, u_eye, atol=1e-14, rtol=0)
    torch.testing.assert_close(u_none, torch.tensor([0.5, 0.5], dtype=f64), atol=1e-14, rtol=0)


def test_nearly_symmetric_hessian_is_symmetrised():
    args = good()
    H = args["H"].clone()
    H[0, 1] = 1e-8
    u = solve_qp(H, args["F"], args["A"], args["b"])
    torch.testing.assert_close(u, torch.tensor([0.5, 0.5], dtype=f64), atol=1e-7, rtol=0)


def test_bound_beyond_the_float64_range_of_its_row_is_refused():
    # |b_j| / max|a_j| = 1e600: the rescaled problem cannot be formed in float64
    A = torch.tensor([[1e-300, 0.0]], dtype=f64)
    b = torch.tensor([1e300], dtype=f64)
    with pytest.raises(ValueError, match=r"^b must be within the float64 range of A's rows"):
        solve_qp(None, torch.ones(2, dtype=f64), A, b)


@pytest.mark.parametrize("method", ["auto", "general"])
def test_numerically_singular_hessian_is_refused(method):
    # cond(H) ~ 2e15 with a unit diagonal: no rescaling of the variables helps
    H = torch.tensor([[1.0, 1 - 1e-15], [1 - 1e-15, 1.0]], dtype=f64)
    A, b = torch.tensor([[1.0, 0.0]], dtype=f64), torch.ones(1, dtype=f64)
    with pytest.raises(ValueError, match=r"^H must be positive definite to float64 accuracy.*"
                                         r"leading index \(\)"):
        solve_qp(H, torch.ones(2, dtype=f64), A, b, method=method)


@pytest.mark.parametrize("value", ["maybe", "2", "enabled", "nein"])
@pytest.mark.parametrize("return_info", [False, True])
def test_abnet_native_must_be_a_yes_or_a_no(monkeypatch, value, return_info):
    # (an unknown spelling once left the compiled path on: "no" did not turn it off)
    monkeypatch.setenv("ABNET_NATIVE", value)
    with pytest.raises(ValueError, match=r"^ABNET_NATIVE must be one of 0, 1, false, true, no, "
                                         rf"yes, off, on \(any case.*received '{value}'$"):
        solve_qp(**good(), return_info=return_info)


def _qp(q):
    """A valid QP with ``q`` variables: the unit box and one row ``Σu <= 1``."""
    A = torch.cat((torch.eye(q, dtype=f64), torch.ones(1, q, dtype=f64)))
    return {"H": torch.eye(q, dtype=f64), "F": -torch.ones(q, dtype=f64), "A": A,
            "b": torch.ones(q + 1, dtype=f64)}


@pytest.mark.parametrize("native", ["1", "0"])
@pytest.mark.parametrize("return_info", [False, True])
@pytest.mark.parametrize("q", [2, 3])
def test_meta_tensors_are_refused_by_name(monkeypatch, native, return_info, q):
    # (it ended in torch's "Cannot copy out of meta tensor; no data!")
    monkeypatch.setenv("ABNET_NATIVE", native)
    args = {k: t.to("meta") for k, t in _qp(q).items()}
    with pytest.raises(ValueError, match=r"^H, F, A, b must hold values to solve with, received "
                                         r"tensors on the meta device \(H: meta, F: meta, A: "
                                         r"meta, b: meta\)$"):
        solve_qp(**args, return_info=return_info)


@pytest.mark.parametrize("native", ["1", "0"])
@pytest.mark.parametrize("return_info", [False, True])
@pytest.mark.parametrize("q", [2, 3])
@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
@pytest.mark.parametrize("name,layout", [("A", "sparse_coo"), ("A", "sparse_csr"),
                                         ("H", "sparse_coo"), ("F", "sparse_coo"),
                                         ("b", "sparse_coo")])
def test_sparse_tensors_are_refused_by_name(monkeypatch, native, return_info, q, name, layout):
    # (it ended in torch's "unsupported memory format option Contiguous" or "Could not run
    # 'aten::amax' with arguments from the 'SparseCPU' backend")
    monkeypatch.setenv("ABNET_NATIVE", native)
    args = _qp(q)
    args[name] = args[name].to_sparse_csr() if layout == "sparse_csr" else args[name].to_sparse()
    with pytest.raises(ValueError, match=rf"^{name} must be a dense tensor \(layout "
                                         rf"torch\.strided\), received layout torch\.{layout}: "
                                         r"call \.to_dense\(\) on it$"):
        solve_qp(**args, return_info=return_info)
