"""The Python examples of docs/safety_filter.md run and print what the page says."""

import contextlib
import importlib.util
import io
import re
from pathlib import Path

PAGE = Path(__file__).resolve().parents[1] / "docs" / "safety_filter.md"


def test_the_pages_examples_print_what_their_comments_say():
    blocks = re.findall(r"```python\n(.*?)```", PAGE.read_text(), re.S)
    assert len(blocks) >= 3, "the page lost its python examples"
    scope: dict = {}
    checked = 0
    for block in blocks:  # one session, in order, as a reader would paste them
        needs = re.findall(r"^import (highway_env|stable_baselines3)\b", block, re.M)
        if any(importlib.util.find_spec(name) is None for name in needs):
            continue  # an optional extra that is not installed
        said = re.findall(r"^print\(.*?\)\s+# (.*?)(?::|$)", block, re.M)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(block, str(PAGE), "exec"), scope)  # noqa: S102 - our own page
        printed = out.getvalue().splitlines()
        assert len(said) == len(printed)
        for claim, line in zip(said, printed, strict=True):
            assert line == claim.strip(), (line, claim)
        checked += len(said)
    assert checked >= 2
