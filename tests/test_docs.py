"""The README and docs/ link to each other's files and sections: every relative link must land.

The measurements moved from the README to docs/results.md (2026-12-25); a link to a section that
moved, or to a file that was renamed, would otherwise break silently.
"""

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but - and _ dropped, spaces to -."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def headings(page: Path) -> list[str]:
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    return [m.group(1) for m in re.finditer(r"^#{1,6} (.+)$", text, re.M)]


def anchors(page: Path) -> set[str]:
    """Every heading's anchor; a repeated one gets -1, -2, … as on GitHub."""
    out: set[str] = set()
    for h in headings(page):
        s = base = slug(h)
        k = 0
        while s in out:
            k += 1
            s = f"{base}-{k}"
        out.add(s)
    return out


def test_slug_matches_githubs_rule():
    # worked by hand from GitHub's rule, on headings of this README
    assert slug("Real photographs: `workbench bench artdeco` (the Paris Art-deco facades)") == \
        "real-photographs-workbench-bench-artdeco-the-paris-art-deco-facades"
    assert slug("Each instance moved on its own (`workbench/instances.py`): `instances.png`, the `instances` rows") == \
        "each-instance-moved-on-its-own-workbenchinstancespy-instancespng-the-instances-rows"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_lands(page):
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    broken = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):  # http(s), mailto: not checked here (no network)
            continue
        path, _, anchor = target.partition("#")
        anchor = unquote(anchor)
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no file {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no section #{anchor} in {dest.name}")
    assert not broken, f"{page.name}: " + "; ".join(broken)


# "see **X**" in a page, "the README's **X**" in docs/results.md: X is the start of a heading
CROSS = re.compile(r"(?:see|README's) \*\*([^*]+)\*\*")


@pytest.mark.parametrize("page", [ROOT / "README.md", ROOT / "docs" / "results.md"], ids=lambda p: p.name)
def test_every_named_section_exists(page):
    names = [re.sub(r"[`*]", "", h) for q in (ROOT / "README.md", ROOT / "docs" / "results.md") for h in headings(q)]
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    missing = [x for x in CROSS.findall(text) if not any(n.startswith(x) for n in names)]
    assert not missing, f"{page.name} names sections that are in neither README.md nor docs/results.md: {missing}"
