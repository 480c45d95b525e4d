"""The compiled library's cache (abnet/qp/_native.py): only a private, verified file is loaded.

A library planted in a cache others can write must not run; a relative ``ABNET_CACHE`` turns
the C path off with one warning; a truncated or altered cached library is rebuilt, not mapped
(a truncated ELF file can kill the process with SIGBUS, so that part runs in a subprocess); the
rebuilt library gives the tensor code's results.
"""

import json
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

pytestmark = [
    pytest.mark.skipif(os.name != "posix", reason="POSIX file modes"),
    pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None, reason="no C compiler"),
]
COMPILER = os.environ.get("CC", "cc")
SRC = str(Path(_native.__file__).parents[2])


@pytest.fixture(autouse=True)
def fresh_load(monkeypatch):
    # as in a fresh process: neither the C library nor the C++ operator loaded
    monkeypatch.setattr(_op, "_loaded", None)
    _native._load.cache_clear()
    _op._load.cache_clear()
    yield
    _native._load.cache_clear()
    _op._load.cache_clear()


def _plant(folder: Path, marker: Path) -> Path:
    """A shared library under the cache's name whose constructor writes ``marker`` when loaded."""
    source = folder.parent / "planted.c"
    source.write_text('#include <stdio.h>\n__attribute__((constructor)) static void run(void)'
                      f' {{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}\n'
                      "int abnet_qp_forward(void) { return 0; }\n")
    path = folder / f"qp_native_{_native._tag(COMPILER)}.so"
    subprocess.run([COMPILER, "-shared", "-fPIC", str(source), "-o", str(path)], check=True)
    data = path.read_bytes()
    record = _native._digest(data)
    (folder / path.with_suffix(".json").name).write_text(json.dumps(record))
    return path


@pytest.mark.parametrize("mode", [0o777, 0o1777, 0o770])
def test_a_library_planted_in_a_cache_others_can_write_is_not_loaded(tmp_path, monkeypatch,
                                                                      mode):
    cache, marker = tmp_path / "cache", tmp_path / "ran"
    cache.mkdir()
    _plant(cache, marker)
    cache.chmod(mode)
    monkeypatch.setenv("ABNET_CACHE", str(cache))
    with pytest.warns(RuntimeWarning, match=rf"the cache {cache} is writable by others") as rec:
        assert _native.library() is None
    assert len(rec) == 1 and "\n" not in str(rec[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per process
        assert _native.library() is None
    assert not marker.exists()
    H, F, A, b = cbf_instances(20, 2, 2, torch.Generator().manual_seed(1))
    u = solve_qp(H, F, A, b)  # the tensor code runs
    monkeypatch.setenv("ABNET_NATIVE", "0")
    torch.testing.assert_close(u, solve_qp(H, F, A, b), atol=0, rtol=0)


def test_a_planted_library_that_disagrees_with_its_record_is_rebuilt_not_loaded(tmp_path,
                                                                                monkeypatch):
    cache, marker = tmp_path / "cache", tmp_path / "ran"
    cache.mkdir(mode=0o700)
    path = _plant(cache, marker)
    path.with_suffix(".json").write_text(json.dumps({"size": 1, "sha256": "0" * 64}))
    monkeypatch.setenv("ABNET_CACHE", str(cache))
    lib = _native.library()
    assert lib is not None and hasattr(lib, "abnet_qp_info")  # the real library, rebuilt
    assert not marker.exists()
    assert json.loads(path.with_suffix(".json").read_text()) == _native._digest(path.read_bytes())


def test_a_group_writable_cached_library_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "cache"))
    assert _native.library() is not None
    (path,) = (tmp_path / "cache").glob("*.so")
    path.chmod(0o777)
    inode = path.stat().st_ino
    _native._load.cache_clear()
    assert _native.library() is not None
    assert path.stat().st_ino != inode and not path.stat().st_mode & 0o022


def test_the_cache_folder_is_created_private(tmp_path, monkeypatch):
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "new" / "cache"))
    old = os.umask(0o002)
    try:
        assert _native.library() is not None
    finally:
        os.umask(old)
    assert (tmp_path / "new" / "cache").stat().st_mode & 0o777 == 0o700


def test_the_default_cache_made_group_writable_earlier_is_narrowed(tmp_path, monkeypatch):
    monkeypatch.delenv("ABNET_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    (tmp_path / "xdg" / "abnet").mkdir(parents=True)
    (tmp_path / "xdg" / "abnet").chmod(0o775)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _native.library() is not None
    assert (tmp_path / "xdg" / "abnet").stat().st_mode & 0o777 == 0o700
    assert len(list((tmp_path / "xdg" / "abnet").glob("*.so"))) == 1


def test_a_relative_abnet_cache_warns_and_the_tensor_code_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ABNET_CACHE", "cache")
    with pytest.warns(RuntimeWarning, match="ABNET_CACHE=cache is a relative path"):
        assert _native.library() is None
    assert not (tmp_path / "cache").exists()  # nothing built against the working folder
    H, F, A, b = cbf_instances(20, 2, 2, torch.Generator().manual_seed(2))
    u = solve_qp(H, F, A, b)
    monkeypatch.setenv("ABNET_NATIVE", "0")
    torch.testing.assert_close(u, solve_qp(H, F, A, b), atol=0, rtol=0)


_CHILD = """
import torch, sys
sys.path.insert(0, "qp_tests")
from qp_problems import cbf_instances
from abnet.qp import _native, _op, solve_qp
assert _native.library() is not None, "not rebuilt"
H, F, A, b = cbf_instances(200, 3, 2, torch.Generator().manual_seed(4))
u = solve_qp(H, F, A, b, method="explicit")
import os
os.environ["ABNET_NATIVE"] = "0"
ref = solve_qp(H, F, A, b, method="explicit")
print(float(((u - ref).abs() / (1 + ref.abs())).max()))
"""


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_damaged_cached_library_is_rebuilt_in_a_fresh_process(tmp_path, damage):
    cache = tmp_path / "cache"
    env = {**os.environ, "ABNET_CACHE": str(cache), "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    env.pop("ABNET_NATIVE", None)
    (tmp_path / "qp_tests").symlink_to(Path(__file__).parent)

    def child():
        return subprocess.run([sys.executable, "-c", _CHILD], env=env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=300)

    first = child()
    assert first.returncode == 0, first.stderr
    (path,) = cache.glob("*.so")
    good = path.read_bytes()
    damaged = {"truncate": good[: len(good) // 2],
               "flip": good[:-64] + bytes(b ^ 0xFF for b in good[-64:])}[damage]
    path.write_bytes(damaged)
    second = child()
    assert second.returncode == 0, (second.returncode, second.stderr[-2000:])
    assert "RuntimeWarning" not in second.stderr
    rebuilt = path.read_bytes()
    assert rebuilt != damaged and len(rebuilt) == len(good)  # rebuilt
    assert json.loads(path.with_suffix(".json").read_text()) == _native._digest(rebuilt)
    assert float(second.stdout.strip()) <= 1e-12
