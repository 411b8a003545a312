"""The README and docs/: every relative link resolves (a file, a folder, or a heading)."""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")
#: Links into build/: files a test writes (not committed), each with the test that writes
#: it; the link holds if that test names the path.
BUILD_OUTPUTS = {"build/watch/page.png": "tests/watch/test_browser.py"}


def _anchors(page: Path) -> set:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for line in page.read_text().splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    bad = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+://|mailto:", target):
            continue
        path, _, anchor = target.partition("#")
        where = (page.parent / path).resolve() if path else page
        output = where.relative_to(REPO).as_posix() if where.is_relative_to(REPO) else None
        if output in BUILD_OUTPUTS:
            writer = REPO / BUILD_OUTPUTS[output]
            if not (writer.exists() and Path(output).name in writer.read_text()):
                bad.append(f"{target}: {BUILD_OUTPUTS[output]} does not write it")
            continue
        if not where.exists():
            bad.append(f"{target}: no such file")
        elif anchor and where.suffix == ".md" and anchor not in _anchors(where):
            bad.append(f"{target}: no heading #{anchor} in {where.name}")
    assert not bad, f"{page.name}: " + "; ".join(bad)
