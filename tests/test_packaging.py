"""The release files agree with the package: version, date, license, shipped data."""

import importlib
import re
import sys
from pathlib import Path

import pytest

import abnet
import abnet.envs

ROOT = Path(__file__).resolve().parents[1]


def _latest_release():
    text = (ROOT / "CHANGELOG.md").read_text()
    match = re.search(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", text, re.M)
    assert match, "no release heading '## [X.Y.Z] - YYYY-MM-DD' in CHANGELOG.md"
    return match.groups()


def test_changelog_and_citation_name_this_version():
    version, date = _latest_release()
    assert version == abnet.__version__
    cff = (ROOT / "CITATION.cff").read_text()
    assert re.search(r"^version: (\S+)$", cff, re.M).group(1) == version
    assert re.search(r'^date-released: "?([\d-]+)"?$', cff, re.M).group(1) == date
    assert "arXiv:2406.13025" in cff and "https://arxiv.org/abs/2406.13025" in cff


@pytest.mark.skipif(sys.version_info < (3, 11), reason="tomllib is Python >= 3.11")
def test_pyproject_reads_the_version_and_ships_the_data():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" in project["project"]["dynamic"]
    tool = project["tool"]["setuptools"]
    assert tool["dynamic"]["version"] == {"attr": "abnet._version.__version__"}
    assert project["project"]["license"] == "MIT"
    data = tool["package-data"]
    assert "py.typed" in data["abnet"] and {"_native.c", "_op.cpp"} <= set(data["abnet.qp"])
    assert (ROOT / "src" / "abnet" / "py.typed").is_file()
    # the entry point names the function the fast suite tests (tests/envs/test_gym.py)
    module, attr = project["project"]["entry-points"]["gymnasium.envs"]["abnet"].split(":")
    assert getattr(importlib.import_module(module), attr) is abnet.envs.register_gym_envs


def test_license_is_mit():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the abnet developers" in text
