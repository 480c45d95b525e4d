"""Bad inputs to abnet.nn: each is a clear error naming the argument, or a correct result."""

from __future__ import annotations

import pytest
import torch
from nn_helpers import DT, observations, robot_states

from abnet.nn import ABNet, BarrierNet, certify, merge


def _build(hocbf, **kw):
    return lambda: ABNet(hocbf, kw.pop("in_features", 5), dtype=DT, **kw)


CONSTRUCTION = [
    ("zero heads", {"heads": 0}, ValueError, r"heads must be a positive int, got 0"),
    ("heads a bool", {"heads": True}, ValueError, r"heads must be a positive int, got True"),
    ("zero inputs", {"in_features": 0}, ValueError, r"in_features must be a positive int, got 0"),
    ("unknown lower", {"lower": "both"}, ValueError,
     r"lower must be one of \('shared', 'per_head'\), got 'both'"),
    ("unknown penalty", {"penalty": "relu"}, ValueError,
     r"penalty must be one of \('sigmoid', 'softplus'\), got 'relu'"),
    ("zero penalty scale", {"penalty_scale": 0.0}, ValueError,
     r"penalty_scale must be a positive number, got 0.0"),
    ("zero h_eps", {"h_eps": 0.0}, ValueError, r"h_eps must be a positive number, got 0.0"),
    ("dropout of 1.5", {"dropout": 1.5}, ValueError, r"dropout must be in \[0, 1\), got 1.5"),
    ("unknown qp_method", {"qp_method": "fast"}, ValueError,
     r"qp_method must be one of \('auto', 'explicit', 'general'\), got 'fast'"),
    ("unknown on_infeasible", {"on_infeasible": "ignore"}, ValueError,
     r"on_infeasible must be one of \('relax', 'raise'\), got 'ignore'"),
    ("activation by name", {"activation": "relu"}, TypeError,
     r"activation must be a callable that returns an nn.Module .* got 'relu'"),
    ("activation an instance", {"activation": torch.nn.ReLU()}, TypeError,
     r"activation must be a callable that returns an nn.Module"),
    ("learn_H a string", {"learn_H": "yes"}, TypeError, r"learn_H must be a bool, got str"),
    ("per-head branches != heads", {"heads": 3, "lower": "per_head", "lower_branches": 2},
     ValueError, r"lower_branches must be 3 \(= heads\) for lower='per_head', got 2"),
]


@pytest.mark.parametrize(("case", "kw", "error", "message"), CONSTRUCTION,
                         ids=[c[0] for c in CONSTRUCTION])
def test_construction(robot_hocbf, case, kw, error, message):
    with pytest.raises(error, match=message):
        _build(robot_hocbf, **kw)()


def test_construction_without_an_hocbf():
    with pytest.raises(TypeError, match=r"hocbf must be an abnet.cbf.HOCBF .* got NoneType"):
        ABNet(None, 5)
    with pytest.raises(TypeError, match=r"BarrierNet has one head and no 'heads' argument"):
        BarrierNet(object(), 5, heads=2)


@pytest.fixture()
def model(robot_hocbf):
    torch.manual_seed(0)
    return ABNet(robot_hocbf, 5, hidden=(8,), heads=2, dtype=DT)


X, Z = robot_states(3, seed=0), observations(3, seed=1)
FORWARD = [
    ("x unbatched", lambda m: m(X[0], Z), ValueError, r"x must have shape \(B, 4\), got \(4,\)"),
    ("x a list", lambda m: m(X.tolist(), Z), TypeError, r"x must be a torch.Tensor, got list"),
    ("z of the wrong width", lambda m: m(X, Z[:, :4]), ValueError,
     r"z must have shape \(B, 5\) or \(2, B, 5\) with B=3 from x, got \(3, 4\)"),
    ("z of another batch", lambda m: m(X, Z[:2]), ValueError, r"with B=3 from x, got \(2, 5\)"),
    ("z in float32", lambda m: m(X, Z.float()), TypeError,
     r"z must have the model's dtype torch.float64 and device cpu, got dtype torch.float32"),
    ("z_lower of the wrong width", lambda m: m(X, Z, z_lower=Z[:, :3]), ValueError,
     r"z_lower must have shape \(B, 5\) with B=3 from x, got \(3, 3\)"),
    ("per-head z without z_lower", lambda m: m(X, Z.expand(2, 3, 5)), ValueError,
     r"pass z_lower=\.\.\. with per-head z"),
    ("losses of the wrong length", lambda m: m.set_weights_from_losses([1.0]), ValueError,
     r"losses must have shape \(2,\), one per head, got \(1,\)"),
    ("negative loss", lambda m: m.set_weights_from_losses([1.0, -1.0]), ValueError,
     r"losses must be positive and finite, got \[1.0, -1.0\]"),
]


@pytest.mark.parametrize(("case", "call", "error", "message"), FORWARD,
                         ids=[c[0] for c in FORWARD])
def test_forward(model, case, call, error, message):
    with pytest.raises(error, match=message):
        call(model)


def _cert(m, **kw):
    u, info = m(X, Z, return_info=True)
    args = {"u": u, "lower": info.lower, "top": info.fused_top, **kw}
    return certify(m.hocbf, X, args.pop("u"), args.pop("lower"), args.pop("top"), **args)


CERTIFY = [
    ("qp_feasible of floats", {"qp_feasible": torch.ones(3)}, TypeError,
     r"qp_feasible must be a bool tensor of shape \(3,\), received torch.float32"),
    ("qp_feasible of another batch", {"qp_feasible": torch.ones(4, dtype=torch.bool)},
     ValueError, r"qp_feasible of shape \(4,\) does not broadcast to the certificate's \(3,\)"),
    ("negative tol", {"tol": -1.0}, ValueError, r"tol must be a nonnegative number, received -1"),
    ("u of the wrong size", {"u": torch.zeros(3, 1, dtype=DT)}, ValueError,
     r"u must be a tensor of shape \(\.\.\., 2\), received \(3, 1\)"),
    ("top a list", {"top": [1.0]}, TypeError, r"top must be a floating-point tensor"),
    ("lower missing", {"lower": None}, ValueError, r"lower must hold 1 lower-order penalties"),
]


@pytest.mark.parametrize(("case", "kw", "error", "message"), CERTIFY,
                         ids=[c[0] for c in CERTIFY])
def test_certify(model, case, kw, error, message):
    with pytest.raises(error, match=message):
        _cert(model, **kw)


def test_certificate_explain_index(model):
    _, info = model(X, Z, return_info=True)
    with pytest.raises(ValueError, match=r"index must have 1 entries \(the leading dims \(3,\)\)"):
        info.certificate.explain()
    assert isinstance(info.certificate.explain(2), str)


def test_nan_state_is_never_certified(robot_hocbf):
    # a NaN control (a diverged run) at a valid state fails the margin check; a NaN state
    # fails the first one
    x = X.clone()
    u = torch.full((3, 2), float("nan"), dtype=DT)
    lower, top = torch.ones(3, 1, 1, dtype=DT), torch.ones(3, 1, dtype=DT)
    cert = certify(robot_hocbf, x, u, lower, top)
    assert not bool(cert.holds.any())
    x[1] = float("nan")
    cert = certify(robot_hocbf, x, torch.zeros(3, 2, dtype=DT), lower, top)
    assert not bool(cert.holds[1]) and "psi_0 = nan" in cert.explain(1)


MERGE = [
    ("other activation", {"activation": torch.nn.Tanh}, r"same activation, got ReLU \(a\)"),
    ("other dropout", {"dropout": 0.5}, r"same dropout, got 0.0 \(a\) and 0.5 \(b\)"),
    ("other lower sizes", {"lower_hidden": (4,)},
     r"same lower-branch layer sizes, got \(8,\) \(a\) and \(4,\) \(b\)"),
    ("other penalty map", {"penalty": "softplus"}, r"same penalty, got \('sigmoid', 4.0\) \(a\)"),
    ("other dtype", {"dtype": torch.float32}, r"same dtype, got torch.float64 \(a\)"),
]


@pytest.mark.parametrize(("case", "kw", "message"), MERGE, ids=[c[0] for c in MERGE])
def test_merge_mismatch(model, robot_hocbf, case, kw, message):
    other = ABNet(robot_hocbf, 5, hidden=(8,), **{"dtype": DT, **kw})
    with pytest.raises(ValueError, match=message):
        merge(model, other, tie="first")


def test_merge_unknown_tie(model):
    with pytest.raises(ValueError, match=r"tie must be one of None, 'first', 'mean', got 'last'"):
        merge(model, model, tie="last")
    # a model merged with itself keeps its shared branch and doubles its heads
    both = merge(model, model)
    assert both.heads == 4
    u, _ = model(X, Z, return_info=True)
    torch.testing.assert_close(both(X, Z), u, rtol=0, atol=1e-12)
