"""The README's usage example runs and produces a certified safe control."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)  # noqa: S102 - our own README
    u, info = scope["u"], scope["info"]
    assert u.shape == (1, 2) and u.dtype == torch.float64
    assert info.u_heads.shape == (10, 1, 2)
    assert info.certified
