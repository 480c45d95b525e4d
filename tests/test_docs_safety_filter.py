"""The Python examples of docs/safety_filter.md run and print what the page says."""

import contextlib
import io
import re
from pathlib import Path

PAGE = Path(__file__).resolve().parents[1] / "docs" / "safety_filter.md"


def test_the_pages_examples_print_what_their_comments_say():
    blocks = re.findall(r"```python\n(.*?)```", PAGE.read_text(), re.S)
    assert len(blocks) >= 2, "the page lost its python examples"
    scope: dict = {}
    for block in blocks:  # one session, in order, as a reader would paste them
        said = re.findall(r"^print\(.*?\)\s+# (.*?)(?::|$)", block, re.M)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(block, str(PAGE), "exec"), scope)  # noqa: S102 - our own page
        printed = out.getvalue().splitlines()
        assert len(said) == len(printed) >= 1
        for claim, line in zip(said, printed, strict=True):
            assert line == claim.strip(), (line, claim)
