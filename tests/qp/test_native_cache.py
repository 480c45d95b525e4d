"""The compiled library's cache (abnet/qp/_native.py): only a private, verified file is loaded.

A library planted in a cache others can write must not run; a relative ``ABNET_CACHE``, or a
path to the cache on which another user could replace a folder (a folder others may write
without the sticky bit, another user's folder or symbolic link), turns the C path off with one
warning naming the part at fault (:data:`BAD_CACHES`); a truncated or altered cached library is
rebuilt, not mapped (a truncated ELF file can kill the process with SIGBUS, so that part runs in
a subprocess), and a file swapped in after its hash was checked is not the one loaded; the
rebuilt library gives the tensor code's results. ``CC`` and ``CXX`` are split into words as a
shell would, a missing C compiler gives one warning, and ``ABNET_NATIVE`` takes 0/1, no/yes,
false/true and off/on.
"""

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from qp_problems import cbf_instances

from abnet.qp import _native, _op, solve_qp
from abnet.qp._check import check_inputs

COMPILER = os.environ.get("CC", "cc")
CC_WORDS = shlex.split(COMPILER) or ["cc"]  # (CC="ccache gcc": a command of several words)
pytestmark = [
    pytest.mark.skipif(os.name != "posix", reason="POSIX file modes"),
    pytest.mark.skipif(shutil.which(CC_WORDS[0]) is None, reason="no C compiler"),
]
ROOT = os.name == "posix" and os.geteuid() == 0
OTHER = 65534  # nobody / nogroup: the other user and group of the os.chown cases (root only)
NEEDS_CHOWN = "another user's folder or link is made with os.chown, which only root may do"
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


def _planted_library(path: Path, marker: Path) -> Path:
    """A shared library at ``path`` whose constructor writes ``marker`` when it is loaded."""
    source = path.with_suffix(".c")
    source.write_text('#include <stdio.h>\n__attribute__((constructor)) static void run(void)'
                      f' {{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}\n'
                      "int abnet_qp_forward(void) { return 0; }\n")
    subprocess.run([*CC_WORDS, "-shared", "-fPIC", str(source), "-o", str(path)], check=True)
    source.unlink()
    return path


def _plant(folder: Path, marker: Path) -> Path:
    """A shared library under the cache's name whose constructor writes ``marker`` when loaded."""
    path = _planted_library(folder / f"qp_native_{_native._tag(COMPILER)}.so", marker)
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


@pytest.fixture(scope="module")
def built_cache(tmp_path_factory):
    """A private cache that holds this compiler's library (built once for the module)."""
    folder = tmp_path_factory.mktemp("built") / "cache"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ABNET_CACHE", str(folder))
        patch.delenv("ABNET_NATIVE", raising=False)
        _native._load.cache_clear()
        assert _native.library() is not None
        _native._load.cache_clear()
    return folder


def _file(tmp_path: Path) -> Path:
    path = tmp_path / "file"
    path.write_text("not a folder\n")
    return path


def _is_a_file(tmp_path):
    cache = _file(tmp_path)
    return cache, rf"ABNET_CACHE={re.escape(str(cache))} is not a folder"


def _file_on_the_way(tmp_path):
    path = _file(tmp_path)
    cache = path / "cache"
    return cache, rf"ABNET_CACHE={re.escape(str(cache))}: {re.escape(str(path))} is not a folder"


def _writable_on_the_way(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    return shared / "cache", (rf"{re.escape(str(shared))} on its way may be written by other "
                              r"users \(mode 0777, no sticky bit\)")


def _others_folder_on_the_way(mode):
    def setup(tmp_path):
        theirs = tmp_path / "theirs"
        theirs.mkdir()
        (theirs / "cache").mkdir(mode=0o700)  # (this user's own cache, in another's folder)
        os.chown(theirs, OTHER, OTHER)
        theirs.chmod(mode)
        return theirs / "cache", (rf"{re.escape(str(theirs))} on its way belongs to another "
                                  rf"user \(uid {OTHER}\)")
    return setup


def _others_link(on_the_way):
    def setup(tmp_path):
        real, link = tmp_path / "real", tmp_path / "link"
        real.mkdir(mode=0o700)
        link.symlink_to(real)
        os.lchown(link, OTHER, OTHER)
        return link / "cache" if on_the_way else link, (
            rf"{re.escape(str(link))} is a symbolic link of another user \(uid {OTHER}\)")
    return setup


# Caches the C path must refuse, with one warning naming the part of the path at fault:
# case -> (needs root, setup(tmp_path) -> (ABNET_CACHE, the warning's pattern))
BAD_CACHES = {
    "ABNET_CACHE names a file": (False, _is_a_file),
    "a file on the way": (False, _file_on_the_way),
    "a folder on the way every user may write, no sticky bit": (False, _writable_on_the_way),
    "another user's folder on the way": (True, _others_folder_on_the_way(0o755)),
    "another user's sticky folder on the way": (True, _others_folder_on_the_way(0o1777)),
    "another user's symbolic link on the way": (True, _others_link(on_the_way=True)),
    "another user's symbolic link as the cache": (True, _others_link(on_the_way=False)),
}


@pytest.mark.parametrize("case", list(BAD_CACHES))
def test_a_cache_on_a_path_others_could_change_is_refused_with_one_warning(tmp_path,
                                                                           monkeypatch, case):
    needs_root, setup = BAD_CACHES[case]
    if needs_root and not ROOT:
        pytest.skip(NEEDS_CHOWN)
    cache, message = setup(tmp_path)
    monkeypatch.setenv("ABNET_CACHE", str(cache))
    with pytest.warns(RuntimeWarning, match=message) as rec:
        assert _native.library() is None
    assert len(rec) == 1 and "\n" not in str(rec[0].message)
    assert "the tensor code runs instead" in str(rec[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per process
        assert _native.library() is None
    assert not list(tmp_path.rglob("*.so"))  # nothing built there
    H, F, A, b = cbf_instances(20, 2, 2, torch.Generator().manual_seed(3))
    u = solve_qp(H, F, A, b)  # the tensor code runs
    monkeypatch.setenv("ABNET_NATIVE", "0")
    torch.testing.assert_close(u, solve_qp(H, F, A, b), atol=0, rtol=0)


@pytest.mark.parametrize("target", ["absolute", "relative"])
def test_ones_own_links_and_sticky_folders_are_followed_until_others_may_rename(tmp_path,
                                                                                monkeypatch,
                                                                                target):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o1777)  # as /tmp: every user may write it, only owners rename their entries
    (shared / "mine").mkdir(mode=0o700)
    (tmp_path / "links").mkdir()
    link = tmp_path / "links" / "cache-link"
    link.symlink_to(shared / "mine" if target == "absolute" else Path("..", "shared", "mine"))
    monkeypatch.setenv("ABNET_CACHE", str(link / "cache"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _native.library() is not None
    assert len(list((shared / "mine" / "cache").glob("*.so"))) == 1
    shared.chmod(0o777)  # without the sticky bit, anyone may put a folder of theirs in its place
    _native._load.cache_clear()
    with pytest.warns(RuntimeWarning, match=rf"{re.escape(str(shared))} on its way may be "
                                            r"written by other users \(mode 0777"):
        assert _native.library() is None


def test_a_folder_on_the_way_its_group_may_write_is_refused_unless_the_group_is_private(
        tmp_path, monkeypatch):
    import grp
    import pwd

    user = pwd.getpwuid(os.geteuid()).pw_name
    own = grp.getgrgid(os.getegid())
    if ROOT:
        other = OTHER
    else:
        others = [g for g in os.getgroups() if grp.getgrgid(g).gr_name != user]
        if not others:
            pytest.skip("no group of another name to give the folder (os.chown needs one "
                        "this user belongs to, or root)")
        other = others[0]
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o775)
    monkeypatch.setenv("ABNET_CACHE", str(shared / "cache"))
    if own.gr_name == user and set(own.gr_mem) <= {user}:
        # a user private group (umask 002 makes ~/.cache so): no one else may write it
        os.chown(shared, -1, own.gr_gid)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert _native.library() is not None
        _native._load.cache_clear()
    os.chown(shared, -1, other)
    shared.chmod(0o775)  # (chown may clear the mode's special bits)
    with pytest.warns(RuntimeWarning, match=rf"{re.escape(str(shared))} on its way may be "
                                            r"written by other users \(mode 0775"):
        assert _native.library() is None


@pytest.mark.parametrize("memfd", [True, False])
def test_the_library_loaded_is_the_file_whose_hash_was_checked(tmp_path, monkeypatch,
                                                               built_cache, memfd):
    # another library renamed into the cache between the check and the load is not loaded
    cache, marker = tmp_path / "cache", tmp_path / "ran"
    shutil.copytree(built_cache, cache)
    monkeypatch.setenv("ABNET_CACHE", str(cache))
    (path,) = cache.glob("*.so")
    planted = _planted_library(tmp_path / "planted.so", marker)
    digest, swapped = _native._digest, []

    def digest_then_swap(data):
        out = digest(data)
        if not swapped:
            os.replace(planted, path)
            swapped.append(path)
        return out

    monkeypatch.setattr(_native, "_digest", digest_then_swap)
    if not memfd:  # (the checked file's own descriptor is loaded then)
        monkeypatch.delattr(os, "memfd_create", raising=False)
    lib = _native.library()
    assert swapped and not marker.exists()
    assert lib is not None and hasattr(lib, "abnet_qp_info")  # the real library
    H, F, A, b = cbf_instances(50, 3, 2, torch.Generator().manual_seed(5))
    assert check_inputs(H, F, A, b, "explicit", "relax").native
    u = solve_qp(H, F, A, b, method="explicit")
    monkeypatch.setenv("ABNET_NATIVE", "0")
    torch.testing.assert_close(u, solve_qp(H, F, A, b, method="explicit"), atol=1e-12, rtol=0)


@pytest.mark.parametrize("form", ["flags", "wrapper", "quoted wrapper"])
def test_cc_is_split_into_words_as_a_shell_would(tmp_path, monkeypatch, form):
    # CC="gcc -O2" or CC="ccache gcc" once turned the C path off without a word
    log = tmp_path / "log"
    tools = tmp_path / ("my tools" if form == "quoted wrapper" else "tools")
    tools.mkdir()
    wrap = tools / "wrap"  # as ccache: runs the command it is given
    wrap.write_text(f'#!/bin/sh\necho "$@" >> "{log}"\nexec "$@"\n')
    wrap.chmod(0o755)
    monkeypatch.setenv("CC", {"flags": f"{COMPILER} -O2",
                              "wrapper": f"{wrap} {COMPILER} -DABNET_WORD",
                              "quoted wrapper": f"'{wrap}' {COMPILER}"}[form])
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "cache"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lib = _native.library()
    assert lib is not None and hasattr(lib, "abnet_qp_info")
    if form != "flags":
        words = log.read_text().split()
        assert words[:len(CC_WORDS)] == CC_WORDS and "-ffp-contract=off" in words
        if form == "wrapper":  # the other words come right after the compiler
            assert words[len(CC_WORDS)] == "-DABNET_WORD"


def test_cxx_is_split_into_words_and_a_missing_cxx_warns_once(tmp_path, monkeypatch):
    cxx = shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CXX", "c++ -DABNET_WORD")
    calls = []

    def build(cc, cxx, out):  # (the real build takes ~15 s; the command is what is tested)
        calls.append((cc, cxx))
        raise OSError("stopped before compiling")

    with monkeypatch.context() as patch:
        patch.setattr(_op, "_build", build)
        with pytest.warns(RuntimeWarning, match="stopped before compiling"):
            assert _op.operator() is None
    assert calls == [([shutil.which(CC_WORDS[0]), *CC_WORDS[1:]], [cxx, "-DABNET_WORD"])]
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    with pytest.warns(RuntimeWarning, match=r"no C\+\+ compiler \(CXX=.*no-such-c\+\+.*the "
                                            r"Python node runs instead.*set CXX") as rec:
        assert _op.operator() is None
    assert len(rec) == 1


def test_no_compiler_on_path_gives_one_warning_naming_the_fix(tmp_path, monkeypatch):
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.setenv("ABNET_CACHE", str(tmp_path / "cache"))
    H, F, A, b = cbf_instances(20, 2, 2, torch.Generator().manual_seed(6))
    with pytest.warns(RuntimeWarning, match=r"no C compiler \(cc is not found on PATH; CC is "
                                            r"not set\); the tensor code runs instead.*set CC "
                                            r"to a C compiler, or ABNET_NATIVE=0") as rec:
        u = solve_qp(H, F.clone().requires_grad_(), A, b)
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process, the C++ operator's build included
        assert _native.library() is None and _op.operator() is None
        monkeypatch.setenv("ABNET_NATIVE", "0")
        _native._load.cache_clear()
        torch.testing.assert_close(u, solve_qp(H, F, A, b), atol=0, rtol=0)


@pytest.mark.parametrize("off,on", [("no", "yes"), ("off", "on"), ("FALSE", " True "),
                                    (" 0\n", "1")])
def test_abnet_native_takes_yes_and_no_in_any_case(monkeypatch, built_cache, off, on):
    # ABNET_NATIVE=no once left the compiled path on
    monkeypatch.setenv("ABNET_CACHE", str(built_cache))
    H, F, A, b = cbf_instances(20, 2, 2, torch.Generator().manual_seed(7))
    monkeypatch.setenv("ABNET_NATIVE", off)
    assert _native.library() is None
    assert not check_inputs(H, F, A, b, "explicit", "relax").native
    with monkeypatch.context() as patch:
        patch.setattr(_op, "_load", lambda cc, cxx: "the operator")
        assert _op.operator() is None
    monkeypatch.setenv("ABNET_NATIVE", on)
    assert _native.library() is not None
    assert check_inputs(H, F, A, b, "explicit", "relax").native


_SWAP_CHILD = """
import glob, os, sys, torch
sys.path.insert(0, "qp_tests")
from qp_problems import cbf_instances
from abnet.qp import _native, solve_qp
size, planted = int(sys.argv[1]), sys.argv[2]
digest, swapped = _native._digest, []
def digest_then_swap(data):  # the operator's library replaced right after its hash is checked
    out = digest(data)
    if len(data) == size and not swapped:
        (path,) = glob.glob(os.path.join(os.environ["ABNET_CACHE"], "qp_op_*.so"))
        os.replace(planted, path)
        swapped.append(path)
    return out
_native._digest = digest_then_swap
H, F, A, b = cbf_instances(3, 2, 2, torch.Generator().manual_seed(4))
print(bool(swapped), solve_qp(H, F.requires_grad_(), A, b).grad_fn.name(), bool(swapped))
"""


def test_the_operator_loaded_is_the_file_whose_hash_was_checked(tmp_path):
    # (torch.ops.load_library would open the cache path again: os.path.realpath of the name)
    built = _native._cache_dir() / f"qp_op_{_op._tag(COMPILER, os.environ.get('CXX', 'c++'))}"
    if not built.with_suffix(".json").is_file():
        pytest.skip("the C++ operator is not in the cache yet (tests/qp/test_op.py builds it)")
    cache, marker = tmp_path / "cache", tmp_path / "ran"
    cache.mkdir(mode=0o700)
    for suffix in (".so", ".json"):
        shutil.copy2(built.with_suffix(suffix), cache / (built.name + suffix))
    planted = _planted_library(tmp_path / "planted.so", marker)
    (tmp_path / "qp_tests").symlink_to(Path(__file__).parent)
    env = {**os.environ, "ABNET_CACHE": str(cache), "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    env.pop("ABNET_NATIVE", None)
    size = (cache / (built.name + ".so")).stat().st_size
    child = subprocess.run([sys.executable, "-c", _SWAP_CHILD, str(size), str(planted)],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr[-2000:]
    assert child.stdout.split() == ["False", "torch::autograd::CppNode<abnet_qp::FastQP>",
                                    "True"]
    assert not marker.exists() and "compiling" not in child.stderr
