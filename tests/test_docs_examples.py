"""Every ```python block in the README, docs/warp_drr.md, docs/conventions.md and docs/registration.md runs as written."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "docs" / "warp_drr.md", ROOT / "docs" / "conventions.md", ROOT / "docs" / "registration.md"]
BLOCKS = [
    pytest.param(block, id=f"{path.name}-{i}")
    for path in DOCS
    for i, block in enumerate(re.findall(r"```python\n(.*?)```", path.read_text(), re.S))
]


@pytest.mark.parametrize("code", BLOCKS)
def test_example_runs(code):
    exec(compile(code, "<docs>", "exec"), {})
