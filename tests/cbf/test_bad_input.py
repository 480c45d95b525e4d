"""Bad inputs to abnet.cbf: each is a clear error naming the argument, or a correct result."""

from __future__ import annotations

import pytest
import torch

from abnet.cbf import (
    HOCBF,
    ControlAffineSystem,
    SafetyConstraint,
    SafetyFilter,
    check_feasibility,
    detect_relative_degree,
)

from . import problems as P

DT = torch.float64


@pytest.fixture(scope="module")
def robot() -> HOCBF:
    con = SafetyConstraint(P.ROBOT2D.b, relative_degree=2, name="obstacle")
    return HOCBF(P.ROBOT2D.system, con, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])


def _x(count: int = 3) -> torch.Tensor:
    return P.ROBOT2D.sample(count, torch.Generator().manual_seed(0))


def _low(count: int = 3) -> torch.Tensor:
    return torch.ones(count, 1, 1, dtype=DT)


# (name, call(hocbf) -> anything, exception, message)
TERMS_AND_ROWS = [
    ("x of ints", lambda h: h.terms(_x().long(), _low()), TypeError,
     r"x must be a floating-point tensor of shape \(\.\.\., 4\), received torch.int64"),
    ("x of the wrong state size", lambda h: h.terms(_x()[:, :3], _low()), ValueError,
     r"x must have shape \(\.\.\., 4\) \(state_dim\), received \(3, 3\)"),
    ("x a scalar", lambda h: h.terms(torch.tensor(1.0, dtype=DT), _low(1)), ValueError,
     r"x must have shape \(\.\.\., 4\) \(state_dim\), received \(\)"),
    ("lower with too many orders", lambda h: h.terms(_x(), torch.ones(3, 1, 2, dtype=DT)),
     ValueError, r"lower must have shape \(\.\.\., 1, 1\) .* received \(3, 1, 2\)"),
    ("lower of another batch", lambda h: h.terms(_x(), _low(4)), ValueError,
     r"leading dims of lower \(4,\) do not broadcast with those of x \(3,\)"),
    ("lower missing", lambda h: h.terms(_x(), None), ValueError,
     r"lower must hold 1 lower-order penalties per constraint"),
    ("top a list", lambda h: h.rows(h.terms(_x(), _low()), [1.0]), TypeError,
     r"top must be a floating-point tensor of shape \(\.\.\., 1\) or \(\.\.\.\), received list"),
    ("top of another batch", lambda h: h.rows(h.terms(_x(), _low()), torch.ones(4, 1, dtype=DT)),
     ValueError, r"leading dims of top \(4,\) do not broadcast with those of terms \(3,\)"),
    ("margin with a wrong control size",
     lambda h: h.terms(_x(), _low()).margin(torch.ones(3, 3, dtype=DT), torch.ones(3, 1, dtype=DT)),
     ValueError, r"u must be a tensor of shape \(\.\.\., 2\), received \(3, 3\)"),
]


@pytest.mark.parametrize(("case", "call", "error", "message"), TERMS_AND_ROWS,
                         ids=[c[0] for c in TERMS_AND_ROWS])
def test_terms_and_rows(robot, case, call, error, message):
    with pytest.raises(error, match=message):
        call(robot)


def _hocbf(**kw):
    con = kw.pop("con", SafetyConstraint(P.ROBOT2D.b, name="obstacle"))
    system = kw.pop("system", P.ROBOT2D.system)
    return lambda: HOCBF(system, con, **kw)


CONSTRUCTION = [
    ("unknown class_k name", _hocbf(class_k="exp"), ValueError,
     r"class_k must be one of \['cubic', 'linear'\], a ClassK or a callable, received 'exp'"),
    ("decreasing class_k", _hocbf(class_k=lambda s: -s), ValueError,
     r"class_k \(<lambda>\) is not class-K: need strictly increasing on \[0, 1\]"),
    ("class_k with alpha(0) != 0", _hocbf(class_k=lambda s: s + 1), ValueError,
     r"need alpha\(0\) = 0, received alpha\(0\) = 1"),
    ("u_min above u_max", _hocbf(u_min=2.0, u_max=1.0), ValueError,
     r"u_min must be <= u_max, received u_min=\[2.0, 2.0\], u_max=\[1.0, 1.0\]"),
    ("u_max NaN", _hocbf(u_max=float("nan")), ValueError, r"u_max must not contain NaN"),
    ("u_max a string", _hocbf(u_max="big"), TypeError, r"u_max must be a float or a \(2,\) tensor"),
    ("relative degree declared too low",
     _hocbf(con=SafetyConstraint(P.MANIPULATOR.b, relative_degree=1, name="arm"),
            system=P.MANIPULATOR.system), ValueError,
     r"'arm'\) was given relative_degree=1 .* the detected relative degree is 2"),
    ("relative degree zero", lambda: SafetyConstraint(P.ROBOT2D.b, relative_degree=0),
     ValueError, r"relative_degree must be a positive int, received 0"),
    ("relative degree a bool", lambda: SafetyConstraint(P.ROBOT2D.b, relative_degree=True),
     ValueError, r"relative_degree must be a positive int, received True"),
    ("max_relative_degree zero", _hocbf(max_relative_degree=0), ValueError,
     r"max_relative_degree must be a positive int, received 0"),
    ("detect with max_order zero",
     lambda: detect_relative_degree(P.ROBOT2D.system, P.ROBOT2D.b, max_order=0), ValueError,
     r"max_order must be a positive int, received 0"),
    ("state_dim zero", lambda: ControlAffineSystem(P.robot_f, P.robot_g, state_dim=0,
                                                  control_dim=2),
     ValueError, r"state_dim must be a positive int, received 0"),
    ("constraint not callable", lambda: SafetyConstraint(3.0), TypeError,
     r"fn must be callable, received float"),
]


@pytest.mark.parametrize(("case", "call", "error", "message"), CONSTRUCTION,
                         ids=[c[0] for c in CONSTRUCTION])
def test_construction(case, call, error, message):
    with pytest.raises(error, match=message):
        call()


FEASIBILITY = [
    ("states of the wrong size", lambda h: check_feasibility(h, _x()[:, :3], lower=1.0, top=1.0),
     ValueError, r"states must have shape \(N, 4\) with N >= 1, received \(3, 3\)"),
    ("one unbatched state", lambda h: check_feasibility(h, _x()[0], lower=1.0, top=1.0),
     ValueError, r"states must have shape \(N, 4\) with N >= 1, received \(4,\)"),
    ("no states", lambda h: check_feasibility(h, _x()[:0], lower=1.0, top=1.0), ValueError,
     r"received \(0, 4\)"),
    ("NaN states", lambda h: check_feasibility(h, _x() * float("nan"), lower=1.0, top=1.0),
     ValueError, r"states must be finite; 3 of 3 rows hold NaN or Inf \(first: row 0\)"),
    ("negative penalty", lambda h: check_feasibility(h, _x(), lower=-1.0, top=1.0), ValueError,
     r"lower penalties must be nonnegative and not NaN, received min -1"),
    ("NaN penalty", lambda h: check_feasibility(h, _x(), lower=1.0, top=float("nan")),
     ValueError, r"top penalties must be nonnegative and not NaN"),
    ("penalty a string", lambda h: check_feasibility(h, _x(), lower="1", top=1.0), TypeError,
     r"lower must be a float or a floating-point tensor, received str"),
    ("lower missing", lambda h: check_feasibility(h, _x(), top=1.0), ValueError,
     r"lower must hold 1 lower-order penalties"),
    ("worst negative", lambda h: check_feasibility(h, _x(), lower=1.0, top=1.0, worst=-1),
     ValueError, r"worst must be a nonnegative int, received -1"),
    ("not an HOCBF", lambda h: check_feasibility(None, _x(), lower=1.0, top=1.0), TypeError,
     r"hocbf must be an abnet.cbf.HOCBF, received NoneType"),
]


@pytest.mark.parametrize(("case", "call", "error", "message"), FEASIBILITY,
                         ids=[c[0] for c in FEASIBILITY])
def test_check_feasibility(robot, case, call, error, message):
    with pytest.raises(error, match=message):
        call(robot)


def test_correct_results_for_edge_inputs(robot):
    # shared penalties of shape (M_low,) broadcast over the batch, like per-state ones
    x = _x(5)
    shared = robot.terms(x, torch.ones(1, dtype=DT))
    per_state = robot.terms(x, _low(5))
    torch.testing.assert_close(shared.psi_all, per_state.psi_all, rtol=0, atol=0)
    # an unbatched state gives unbatched terms
    one = robot.terms(x[0], torch.ones(1, 1, dtype=DT))
    assert one.psi_all.shape == (1, 2) and one.lg.shape == (1, 2)
    torch.testing.assert_close(one.psi_all, per_state.psi_all[0])
    # float32 states in check_feasibility are computed in float64
    frac, info = check_feasibility(robot, x.float(), lower=1.0, top=1.0, worst=0)
    assert frac.dtype == DT and info.worst.shape == (0, 4)


def _u(count: int = 3) -> torch.Tensor:
    return torch.zeros(count, 2, dtype=DT)


# (name, call(hocbf) -> anything, exception, message)
SAFETY_FILTER = [
    ("not an HOCBF", lambda h: SafetyFilter(None), TypeError,
     r"hocbf must be an abnet.cbf.HOCBF, received NoneType"),
    ("penalties of the wrong shape", lambda h: SafetyFilter(h, (1.0, 1.0, 1.0)), ValueError,
     r"penalties must be a float, \(2,\) \(one per order 1..2\) or \(1, 2\) \(per constraint "
     r"and order\), received shape \(3,\)"),
    ("negative penalties", lambda h: SafetyFilter(h, -1.0), ValueError,
     r"penalties must be finite and >= 0, received \[\[-1.0, -1.0\]\]"),
    ("NaN penalties", lambda h: SafetyFilter(h, (1.0, float("nan"))), ValueError,
     r"penalties must be finite and >= 0"),
    ("penalties of a string", lambda h: SafetyFilter(h, "one"), TypeError,
     r"penalties must be a float, \(2,\) or \(1, 2\) values \(orders 1..2\), received str"),
    ("penalties a bool", lambda h: SafetyFilter(h, True), TypeError,
     r"penalties must be a float, \(2,\) or \(1, 2\) values, received a bool"),
    ("H not positive definite", lambda h: SafetyFilter(h, H=[[1.0, 2.0], [2.0, 1.0]]),
     ValueError, r"H must be positive definite"),
    ("H not symmetric", lambda h: SafetyFilter(h, H=[[1.0, 0.5], [0.0, 1.0]]), ValueError,
     r"H must be a finite symmetric matrix"),
    ("H weights not positive", lambda h: SafetyFilter(h, H=[1.0, 0.0]), ValueError,
     r"H as weights must be 2 finite positive values, received \[1.0, 0.0\]"),
    ("H of the wrong shape", lambda h: SafetyFilter(h, H=torch.ones(3, 3)), ValueError,
     r"H must be a float, \(2,\) weights or a \(2, 2\) matrix, received shape \(3, 3\)"),
    ("unknown on_infeasible", lambda h: SafetyFilter(h, on_infeasible="ignore"), ValueError,
     r"on_infeasible must be one of \['relax', 'fallback', 'raise'\], received 'ignore'"),
    ("unknown fallback", lambda h: SafetyFilter(h, fallback="brake"), ValueError,
     r"fallback must be one of \['zero', 'hold'\] or a callable"),
    ("negative margin", lambda h: SafetyFilter(h, margin=-0.1), ValueError,
     r"margin must be finite and >= 0, received \[-0.1\]"),
    ("margin of the wrong shape", lambda h: SafetyFilter(h, margin=(0.1, 0.2)), ValueError,
     r"margin must be a float or \(1,\) values \(one per constraint\), received shape \(2,\)"),
    ("negative tol", lambda h: SafetyFilter(h, tol=-1e-3), ValueError,
     r"tol must be a finite number >= 0, received -0.001"),
    ("x of ints", lambda h: SafetyFilter(h)(_x().long(), _u()), TypeError,
     r"x must be a floating-point tensor of shape \(\.\.\., 4\) \(the state\), received dtype "
     r"torch.int64"),
    ("complex u_nom", lambda h: SafetyFilter(h)(_x(), _u().to(torch.complex128)), TypeError,
     r"u_nom must be a floating-point tensor of shape \(\.\.\., 2\)"),
    ("x of the wrong size", lambda h: SafetyFilter(h)(_x()[:, :3], _u()), ValueError,
     r"x must have shape \(\.\.\., 4\) \(the state\), received \(3, 3\)"),
    ("u_nom of the wrong size", lambda h: SafetyFilter(h)(_x(), torch.zeros(3, 3, dtype=DT)),
     ValueError, r"u_nom must have shape \(\.\.\., 2\) \(the nominal control\), received \(3, 3\)"),
    ("leading dims that do not broadcast", lambda h: SafetyFilter(h)(_x(3), _u(2)), ValueError,
     r"the leading dims of x \(3, 4\) and u_nom \(2, 2\) do not broadcast"),
    ("u_nom of text", lambda h: SafetyFilter(h)(_x(), "fast"), ValueError,
     r"could not convert string to float"),
    ("x on the meta device", lambda h: SafetyFilter(h)(_x().to("meta"), _u().to("meta")),
     ValueError, r"x must be a dense tensor with values, received layout torch.strided on meta"),
    ("sparse x", lambda h: SafetyFilter(h)(_x().to_sparse(), _u()), ValueError,
     r"x must be a dense tensor with values, received layout torch.sparse_coo"),
]


@pytest.mark.parametrize(("case", "call", "error", "message"), SAFETY_FILTER,
                         ids=[c[0] for c in SAFETY_FILTER])
def test_safety_filter(robot, case, call, error, message):
    with pytest.raises(error, match=message):
        call(robot)


def test_safety_filter_edge_inputs(robot):
    filt = SafetyFilter(robot)
    # an empty batch gives an empty result
    u, info = filt(torch.zeros(0, 4, dtype=DT), torch.zeros(0, 2, dtype=DT))
    assert u.shape == (0, 2) and info.feasible.shape == (0,) and info.margin.shape == (0, 1)
    # a nominal control of 1e300 is solved (rescaled by the QP) and meets the bound
    u, info = filt(_x(2), torch.tensor([[1e300, 0.0], [0.1, 0.1]], dtype=DT))
    assert u[0].tolist() == [1.0, 0.0] and info.feasible.tolist() == [True, True]
    # penalties as a (J, M) tensor and one per order give the same filter
    a = SafetyFilter(robot, torch.tensor([[0.5, 2.0]]))(_x(), _u())[0]
    b = SafetyFilter(robot, (0.5, 2.0))(_x(), _u())[0]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
