"""The README's usage example runs and produces a certified safe control."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2, "README lost its python examples"
    scope: dict = {}
    for block in blocks:  # one session, in order, as a reader would paste them
        exec(compile(block, str(README), "exec"), scope)  # noqa: S102 - our own README
    u, info = scope["u"], scope["info"]
    assert u.shape == (1, 2) and u.dtype == torch.float64
    assert info.u_heads.shape == (10, 1, 2)
    assert info.certified
    assert scope["margin"].shape == (1, 1) and scope["merged"].heads == 2
    assert scope["F"].grad is not None and scope["F"].grad.shape == (1024, 2)
