"""The README's head snippet runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_use_a_head_snippet_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    snippet = next(b for b in blocks if "make_head(" in b)
    scope: dict = {}
    exec(compile(snippet, "README.md", "exec"), scope)
    assert tuple(scope["chunk"].shape) == (2, 8, 7)
    assert scope["loss"].dim() == 0
