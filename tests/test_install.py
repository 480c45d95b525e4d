"""The built wheel, installed into a fresh virtual environment, works outside the source tree.

One module-scoped venv (torch from constraints.txt first, then the wheel, as a user would
without the Makefile); each test runs a command of that venv from a folder outside the
source tree, with no PYTHONPATH. About 3 minutes in all, most of it the installs.
"""

import os
import shutil
import subprocess
import sys
import time
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

import abnet

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
MAX_WHEEL_BYTES = 20 * 2**20  # shipped data (pretrained policies) included
_TIMES: dict[str, float] = {}


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(PIP_CONSTRAINT=str(ROOT / "constraints.txt"), PIP_DISABLE_PIP_VERSION_CHECK="1",
               OMP_NUM_THREADS="1")
    return env


def _run(args, cwd, timeout=600):
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=timeout)
    if done.returncode != 0:
        pytest.fail(f"{' '.join(map(str, args))} exited {done.returncode}:\n"
                    f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done.stdout


def _package_files(folder: Path) -> set[str]:
    """Files of a package folder, relative to it (no byte code, no build leftovers)."""
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and ".egg-info" not in str(p)}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The wheel built from a copy of the source (no build/ folder left in the tree)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "source"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    shutil.copytree(ROOT / "src", src / "src", ignore=ignore)
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    # the build backend of this interpreter where it is recent enough (no download, ~20 s less)
    try:
        isolation = int(metadata.version("setuptools").split(".")[0]) < 77
    except metadata.PackageNotFoundError:
        isolation = True
    start = time.perf_counter()
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", tmp / "dist",
          *([] if isolation else ["--no-build-isolation"]), src], cwd=tmp)
    _TIMES["build"] = time.perf_counter() - start
    (wheel,) = (tmp / "dist").glob("abnet-*.whl")
    return wheel


@pytest.fixture(scope="module")
def venv(built, tmp_path_factory):
    """A fresh venv with torch==2.13.0 (constraints.txt) and then the wheel installed."""
    tmp = tmp_path_factory.mktemp("venv")
    start = time.perf_counter()
    _run([sys.executable, "-m", "venv", tmp / "venv"], cwd=tmp)
    # no byte-compiling of torch's ~20k modules: it took two thirds of the install here
    pip = [tmp / "venv" / "bin" / "python", "-m", "pip", "install", "-q", "--no-compile"]
    _run([*pip, "torch==2.13.0"], cwd=tmp)
    _run([*pip, built], cwd=tmp)
    _TIMES["install"] = time.perf_counter() - start
    work = tmp / "work"  # outside the source tree
    work.mkdir()
    return tmp / "venv" / "bin", work


def test_wheel_contents_and_size(built):
    size = built.stat().st_size
    print(f"\n{built.name}: {size / 2**10:.0f} KiB, built in {_TIMES['build']:.1f} s")
    assert built.name == f"abnet-{abnet.__version__}-py3-none-any.whl"
    assert size < MAX_WHEEL_BYTES, f"the wheel is {size / 2**20:.1f} MiB"
    with zipfile.ZipFile(built) as z:
        names = z.namelist()
        metadata = z.read(f"abnet-{abnet.__version__}.dist-info/METADATA").decode()
        entry_points = z.read(f"abnet-{abnet.__version__}.dist-info/entry_points.txt").decode()
    assert {n.split("/")[0] for n in names} == {"abnet", f"abnet-{abnet.__version__}.dist-info"}
    assert f"abnet-{abnet.__version__}.dist-info/licenses/LICENSE" in names
    assert "License-Expression: MIT" in metadata
    assert "[gymnasium.envs]" in entry_points and "abnet.cli:main" in entry_points
    # every file of the source package is in the wheel: modules and package data alike
    shipped = {n[len("abnet/"):] for n in names if n.startswith("abnet/")}
    expected = _package_files(ROOT / "src" / "abnet")
    assert {"qp/_native.c", "qp/_op.cpp", "py.typed"} <= expected
    assert expected - shipped == set()


def test_version_and_import_outside_the_tree(venv):
    bin_dir, work = venv
    print(f"\nvenv with torch and the wheel installed in {_TIMES['install']:.0f} s")
    assert _run([bin_dir / "abnet", "--version"], cwd=work) == f"abnet {abnet.__version__}\n"
    script = (
        "import importlib.metadata as md, importlib.resources as res, pathlib, abnet\n"
        "here = pathlib.Path(abnet.__file__).resolve().parent\n"
        "print(here)\n"
        "print(abnet.__version__, md.version('abnet'))\n"
        "for f in ('qp/_native.c', 'qp/_op.cpp', 'py.typed'):\n"
        "    assert res.files('abnet').joinpath(f).is_file(), f\n"
    )
    out = _run([bin_dir / "python", "-c", script], cwd=work).splitlines()
    installed = Path(out[0])
    assert bin_dir.parent in installed.parents and ROOT not in installed.parents
    assert out[1] == f"{abnet.__version__} {abnet.__version__}"
    # package data, pretrained policies included where the package has them
    assert _package_files(ROOT / "src" / "abnet") - _package_files(installed) == set()


def test_gymnasium_make_without_importing_abnet(venv):
    bin_dir, work = venv
    # gymnasium 1.x has no plugins: the id's module prefix imports abnet.envs
    script = (
        "import sys, gymnasium\n"
        "assert 'abnet' not in sys.modules\n"
        "for name in ('Robot2D', 'Manipulator', 'Driving'):\n"
        "    env = gymnasium.make(f'abnet.envs:abnet/{name}-v0')\n"
        "    obs, info = env.reset(seed=0)\n"
        "    obs, reward, term, trunc, info = env.step(env.action_space.sample())\n"
        "    assert env.observation_space.contains(obs)\n"
        "    print(type(env.unwrapped).__name__, obs.shape, gymnasium.__version__)\n"
    )
    out = _run([bin_dir / "python", "-c", script], cwd=work).splitlines()
    assert [line.split()[0] for line in out] == [
        "Robot2DGymEnv", "ManipulatorGymEnv", "DrivingGymEnv"]
    assert out[2].split()[1:4] == ["(45,", "155,", "3)"]


def test_train_from_the_installed_command(venv):
    bin_dir, work = venv
    out = work / "run"
    start = time.perf_counter()
    _run([bin_dir / "abnet", "train", "robot2d", "--model", "bnet", "--trajectories", "2",
          "--epochs", "1", "--out", out, "--no-progress"], cwd=work)
    print(f"\nabnet train: {time.perf_counter() - start:.0f} s")
    assert (out / "checkpoint.pt").is_file() and (out / "train_summary.json").is_file()


def test_gymnasium_029_plugin_registers_the_ids(venv):
    """gymnasium 0.29 runs the ``gymnasium.envs`` entry point on import (last: it downgrades)."""
    bin_dir, work = venv
    _run([bin_dir / "python", "-m", "pip", "install", "-q", "--no-compile", "gymnasium==0.29.1"],
         cwd=work)
    script = (
        "import gymnasium\n"
        "assert gymnasium.__version__ == '0.29.1', gymnasium.__version__\n"
        "env = gymnasium.make('abnet/Robot2D-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, obs.shape, sorted(\n"
        "    i for i in gymnasium.envs.registry if i.startswith('abnet/')))\n"
    )
    out = _run([bin_dir / "python", "-W", "error::UserWarning", "-c", script], cwd=work)
    assert out.startswith("Robot2DGymEnv (5,)")
    assert "'abnet/Driving-v0', 'abnet/Manipulator-v0', 'abnet/Robot2D-v0'" in out
