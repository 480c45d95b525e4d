"""The C++ operator of solve_qp's small-problem path (abnet/qp/_op.py, _op.cpp).

It must give the Python node's numbers bit for bit (the same C code), say why it declines,
build once into the private cache and load the cached file in later processes without building
again, and after a failed build run the Python node with one warning and not try again. The
tests of tests/qp/test_fast.py run through both.
"""

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from qp_problems import cbf_instances

from abnet.qp import _native, _op, solve_qp

f64 = torch.float64
SRC = str(Path(_native.__file__).parents[2])

pytestmark = pytest.mark.skipif(_op.operator() is None, reason="no C++ compiler")


def gen(seed):
    return torch.Generator().manual_seed(seed)


def _grads(H, F, A, b):
    leaves = [None if t is None else t.clone().requires_grad_() for t in (H, F, A, b)]
    u = solve_qp(*leaves)
    weights = torch.cos(torch.arange(u.numel(), dtype=u.dtype)).view_as(u)
    grads = torch.autograd.grad((u * weights).sum(), [t for t in leaves if t is not None])
    return u, grads


def test_the_operator_and_the_python_node_agree_bit_for_bit(monkeypatch):
    cases = [(1, 1, True, f64), (7, 4, False, f64), (40, 9, True, f64),
             (30, 3, True, torch.float32), (1, 2, False, torch.float32)]
    for n, m, with_H, dtype in cases:
        H, F, A, b = (t.to(dtype) for t in cbf_instances(n, m, 2, gen(n + m)))
        H = H if with_H else None
        u_op, g_op = _grads(H, F, A, b)
        assert u_op.grad_fn.name() == "torch::autograd::CppNode<abnet_qp::FastQP>"
        with monkeypatch.context() as patch:
            patch.setattr(_op, "operator", lambda build=True: None)
            u_py, g_py = _grads(H, F, A, b)
        assert type(u_py.grad_fn).__name__ == "FastQPBackward"
        assert u_op.dtype == u_py.dtype == dtype and torch.equal(u_op, u_py)
        for x, y in zip(g_op, g_py, strict=True):
            assert x.dtype == y.dtype == dtype and torch.equal(x, y)
    # broadcast leading dimensions (an ABNet at batch 1: A shared by the heads)
    H, F, A, b = cbf_instances(4, 3, 2, gen(2))
    args = (H[:1], F.view(4, 1, 2), A[:1], b.view(4, 1, 3))
    u_op, g_op = _grads(*args)
    with monkeypatch.context() as patch:
        patch.setattr(_op, "operator", lambda build=True: None)
        u_py, g_py = _grads(*args)
    assert torch.equal(u_op, u_py) and all(map(torch.equal, g_op, g_py))
    assert g_op[0].shape == (1, 2, 2) and g_op[2].shape == (1, 3, 2)  # summed over the batch


def test_the_status_says_why_it_declined():
    fast_qp = _op.operator()
    H, F, A, b = cbf_instances(4, 3, 2, gen(13))
    u, status = fast_qp(H, F, A, b, False)
    assert status == 0 and torch.equal(u, solve_qp(H, F, A, b))
    zero_A = A.clone()
    zero_A[0, 1] = 0.0
    assert fast_qp(H, F, zero_A, b, False)[1] == 2  # the values: the general path decides
    assert fast_qp(H, F, A.mT.contiguous().mT, b, False)[1] == 1  # the layout
    assert fast_qp(H, F.float(), A, b, False)[1] == 1  # mixed dtypes
    assert fast_qp(*cbf_instances(2, 40, 2, gen(8)), True)[1] == 1  # auto: general at m = 40
    assert fast_qp(*cbf_instances(2, 65, 2, gen(8)), False)[1] == 1  # rows beyond the C path
    assert fast_qp(None, F, A, b[:, :2], False)[1] == 1  # shapes disagree
    assert fast_qp(H, torch._neg_view(F), A, b, False)[1] == 1  # a negated view
    assert fast_qp(H, F.to_sparse(), A, b, False)[1] == 1
    assert fast_qp(H, F.to(torch.complex128), A, b, False)[1] == 1


def test_calls_without_gradients_do_not_build_it(monkeypatch):
    monkeypatch.setattr(_op, "_loaded", None)
    assert _op.operator(build=False) is None  # a fresh process: not loaded, not built
    monkeypatch.setenv("ABNET_NATIVE", "0")
    assert _op.operator() is None


_CHILD = """
import sys, torch
sys.path.insert(0, "qp_tests")
from qp_problems import cbf_instances
from abnet.qp import solve_qp
H, F, A, b = cbf_instances(3, 2, 2, torch.Generator().manual_seed(4))
F.requires_grad_()
print(solve_qp(H, F, A, b).grad_fn.name())
"""


def test_built_once_then_loaded_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    for path in _op._loaded_files():  # this process's build, as a later process finds it
        shutil.copy2(path, cache / path.name)
    stamps = {p.name: p.stat().st_mtime_ns for p in cache.iterdir()}
    (tmp_path / "qp_tests").symlink_to(Path(__file__).parent)
    env = {**os.environ, "ABNET_CACHE": str(cache), "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    env.pop("ABNET_NATIVE", None)
    child = subprocess.run([sys.executable, "-c", _CHILD], env=env, cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr
    assert child.stdout.strip() == "torch::autograd::CppNode<abnet_qp::FastQP>"
    assert "compiling" not in child.stderr  # loaded, not rebuilt
    op_files = {n: s for n, s in stamps.items() if n.startswith("qp_op_")}
    assert op_files and all((cache / n).stat().st_mtime_ns == s for n, s in op_files.items())


def test_a_failed_build_warns_once_and_is_not_tried_again(tmp_path, monkeypatch,
                                                          failing_compiler):
    monkeypatch.setenv("CXX", str(failing_compiler("c++")))
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(_op, "_loaded", None)
    _op._load.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="no such thing"):
            assert _op.operator() is None
        (marker,) = (tmp_path / "cache").glob("qp_op_*.failed")
        assert "no such thing" in marker.read_text()
        assert not list((tmp_path / "cache").glob("qp_op_*.so"))  # nothing half-built left
        _op._load.cache_clear()  # a later process
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert _op.operator() is None
        H, F, A, b = cbf_instances(5, 3, 2, gen(3))
        u = solve_qp(H, F.requires_grad_(), A, b)  # the Python node
        assert type(u.grad_fn).__name__ == "FastQPBackward"
    finally:
        _op._load.cache_clear()
