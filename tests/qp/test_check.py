import pytest
import torch

from abnet.qp import solve_qp

f64 = torch.float64


def good():
    H = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=f64)
    F = torch.tensor([1.0, -1.0], dtype=f64)
    A = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]], dtype=f64)
    b = torch.tensor([1.0, 1.0, 1.0], dtype=f64)
    return H, F, A, b


@pytest.mark.parametrize(
    "index,value,exc,match",
    [
        (1, [1.0, 2.0], TypeError, r"F must be a torch\.Tensor, received list"),
        (
            2,
            torch.ones(3, 2, dtype=torch.int64),
            TypeError,
            r"A must have dtype torch\.float32 "
            r"or torch\.float64, received torch\.int64",
        ),
        (
            3,
            torch.tensor(1.0, dtype=f64),
            ValueError,
            r"b must have shape \(\.\.\., m\) \(at "
            r"least 1 dimensions\), received shape \(\)",
        ),
        (
            2,
            torch.ones(3, 3, dtype=f64),
            ValueError,
            r"A must have shape \(\.\.\., m, q\) with "
            r"q = F\.shape\[-1\] = 2, received A\.shape = \(3, 3\)",
        ),
        (
            3,
            torch.ones(2, dtype=f64),
            ValueError,
            r"b must have shape \(\.\.\., m\) with m = "
            r"A\.shape\[-2\] = 3, received b\.shape = \(2,\)",
        ),
        (
            0,
            torch.eye(3, dtype=f64),
            ValueError,
            r"H must have shape \(\.\.\., q, q\) with q = "
            r"F\.shape\[-1\] = 2, received H\.shape = \(3, 3\)",
        ),
        (1, torch.ones(0, dtype=f64), ValueError, r"F must have shape \(\.\.\., q\) with q >= 1"),
        (
            0,
            torch.tensor([[1.0, 2.0], [0.0, 1.0]], dtype=f64),
            ValueError,
            r"H must be symmetric: received max\|H - H\^T\| = 2 > 1e-05 \* max\|H\| = 2e-05",
        ),
        (
            0,
            torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=f64),
            ValueError,
            r"H must be positive definite, received a matrix that is not at leading index \(\)",
        ),
        (
            1,
            torch.tensor([1.0, float("nan")], dtype=f64),
            ValueError,
            r"F must be finite, received a tensor containing NaN or Inf",
        ),
        (3, torch.tensor([1.0, float("inf"), 1.0], dtype=f64), ValueError, r"b must be finite"),
        (
            2,
            torch.ones(3, 2),
            TypeError,
            r"H, F, A, b must share one dtype, received H: "
            r"torch\.float64, F: torch\.float64, A: torch\.float32, b: torch\.float64",
        ),
    ],
)
def test_bad_inputs(index, value, exc, match):
    args = list(good())
    args[index] = value
    with pytest.raises(exc, match=match):
        solve_qp(*args)


def test_leading_dims_must_broadcast():
    H, F, A, b = good()
    with pytest.raises(
        ValueError,
        match=r"leading dimensions of H, F, A, b do not broadcast, received F: \(5,\), "
        r"A: \(\), b: \(4,\), H: \(\)",
    ):
        solve_qp(H, F.expand(5, 2), A, b.expand(4, 3))


def test_non_spd_reports_batch_index():
    H = torch.eye(2, dtype=f64).repeat(2, 3, 1, 1)
    H[1, 2, 1, 1] = -1.0
    _, F, A, b = good()
    with pytest.raises(ValueError, match=r"not at leading index \(1, 2\)"):
        solve_qp(H, F, A, b)


def test_non_spd_large_q_uses_cholesky():
    H = torch.eye(5, dtype=f64)
    H[4, 4] = 0.0
    with pytest.raises(ValueError, match="H must be positive definite"):
        solve_qp(H, H[0], H[:0], H[0, :0])


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (
            {"method": "fast"},
            r"method must be one of 'auto', 'explicit', 'general', "
            r"received 'fast'",
        ),
        ({"method": None}, r"method must be one of .* received None"),
        (
            {"on_infeasible": "ignore"},
            r"on_infeasible must be one of 'relax', 'raise', "
            r"received 'ignore'",
        ),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        solve_qp(*good(), **kwargs)


def test_explicit_refuses_huge_enumeration():
    A = torch.randn(300, 3, dtype=f64)
    b = torch.ones(300, dtype=f64)
    with pytest.raises(
        ValueError,
        match=r"method='explicit' enumerates 4500251 active sets for "
        r"m = 300, q = 3 \(at most 20000 allowed\); use method='general'",
    ):
        solve_qp(None, torch.zeros(3, dtype=f64), A, b, method="explicit")


def test_mixed_devices():
    H, F, A, b = good()
    A = A.to("meta")
    with pytest.raises(
        ValueError,
        match=r"H, F, A, b must be on one device, received H: cpu, "
        r"F: cpu, A: meta, b: cpu",
    ):
        solve_qp(H, F, A, b)


def test_nearly_symmetric_accepted_and_symmetrised():
    H, F, A, b = good()
    H2 = H.clone()
    H2[0, 1] += 1e-7
    torch.testing.assert_close(solve_qp(H2, F, A, b), solve_qp(0.5 * (H2 + H2.T), F, A, b))
