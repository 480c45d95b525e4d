"""Compile examples/policy_step.cpp against the installed torch (its headers and libtorch).

    python examples/build_policy_step.py [--out examples/policy_step]

The binary runs a policy package and a safety-filter package alike (``abnet export
--checkpoint`` or ``--filter``, ``--format aoti``): the package's metadata says which.

Needs a C++20 compiler (``$CXX``, default ``g++``); takes about a minute (the torch headers).
The binary finds libtorch through an rpath to the installed torch's ``lib`` folder.
"""

from __future__ import annotations

import argparse
import os
import subprocess
from pathlib import Path

import torch
from torch.utils import cpp_extension

HERE = Path(__file__).resolve().parent


def build(out: Path) -> Path:
    """Compile and link the example; returns the binary's path."""
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    lib_dirs = cpp_extension.library_paths()
    command = [os.environ.get("CXX", "g++"), "-O2", "-std=c++20",
               f"-D_GLIBCXX_USE_CXX11_ABI={abi}", str(HERE / "policy_step.cpp"), "-o", str(out)]
    command += [f"-I{path}" for path in cpp_extension.include_paths()]
    command += [flag for path in lib_dirs for flag in (f"-L{path}", f"-Wl,-rpath,{path}")]
    command += ["-ltorch", "-ltorch_cpu", "-lc10"]
    subprocess.run(command, check=True)
    return out


def main() -> None:
    """Build the binary where ``--out`` says and print its path."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "policy_step")
    args = parser.parse_args()
    print(build(args.out))


if __name__ == "__main__":
    main()
