"""The README and docs/: a newcomer's length, and every relative link and #anchor resolves.

Anchors follow GitHub's heading slugs (lower case; punctuation other than ``-`` and ``_`` dropped;
each space a hyphen; a repeated heading gets ``-1``, ``-2``, ...), checked against the headings of
the linked Markdown file, so a renamed section breaks the test rather than the reader's click.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 250

FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
CODE_SPAN = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[(?:[^\]\n]|\][^(\n])*?\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)  # http:, https:, mailto:, ...


def _prose(text: str) -> str:
    """The text without fenced blocks and code spans (a `[x](y)` inside code is not a link)."""
    return CODE_SPAN.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = "".join(ch for ch in text if ch.isalnum() or ch in " -_")
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(FENCE.sub("", page.read_text())):
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(page: Path) -> list[str]:
    return [t for t in LINK.findall(_prose(page.read_text())) if not EXTERNAL.match(t)]


def test_slugs_follow_githubs_rules():
    assert slug("Results in an object store (`--output s3://...`)") == "results-in-an-object-store---output-s3"
    assert slug("The paper's table, reproduced") == "the-papers-table-reproduced"
    assert slug("Kernels, threads and memory") == "kernels-threads-and-memory"
    assert slug("`roilqr evaluate`: the policy under process noise") == "roilqr-evaluate-the-policy-under-process-noise"
    assert (
        slug("Set-up (two commands, fresh machine, Python >= 3.11)") == "set-up-two-commands-fresh-machine-python--311"
    )


def test_the_link_finder_sees_links_and_skips_code(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[a](x.md) ![i](img/p.png) [web](https://e.org) `[c](no.md)`\n```\n[d](no2.md)\n```\n")
    assert links(page) == ["x.md", "img/p.png"]


def test_the_readme_is_short():
    lines = (ROOT / "README.md").read_text().count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines; move details to docs/ (at most {README_MAX_LINES})"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    found = links(page)
    assert page.name != "README.md" or len(found) >= 5, "the link finder found almost nothing in the README"
    broken = []
    for target in found:
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest} is missing")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading with the anchor #{anchor} in {dest.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)
