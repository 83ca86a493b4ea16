"""Every relative link in the README and docs/ resolves inside the repository (file and #anchor), and no doc
points at paths outside it."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", ROOT / "benchmarks" / "README.md", *(ROOT / "docs").glob("*.md")])
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {_slug(m) for m in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M)}


def _links(path: Path):
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # code blocks hold no links
    return [t for t in LINK.findall(text) if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]  # skip http:, mailto:


CASES = [pytest.param(p, t, id=f"{p.relative_to(ROOT)}:{t}") for p in DOCS for t in _links(p)]


def test_there_are_links_to_check():
    assert len(CASES) > 10


@pytest.mark.parametrize("path,target", CASES)
def test_relative_link_resolves_inside_the_repo(path, target):
    file, _, anchor = target.partition("#")
    dest = (path.parent / file).resolve() if file else path
    assert dest.is_relative_to(ROOT), f"{path.name} links outside the repository: {target}"
    assert dest.exists(), f"{path.name}: broken link {target}"
    if anchor and dest.suffix == ".md":
        assert anchor in _anchors(dest), f"{path.name}: {target}: no heading with anchor #{anchor}"


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_paths_outside_the_repo(path):
    text = path.read_text()
    bad = re.findall(r"\.\./shared/\S*|\.gpu2/\S*|/work/\S*", text)
    assert not bad, f"{path.name} names paths outside the repository: {bad}"


def test_slug_rule():
    assert _slug("Evaluation (`mvreg/evaluate.py`)") == "evaluation-mvregevaluatepy"
    assert _slug("Fixed PA + LAT views") == "fixed-pa--lat-views"
