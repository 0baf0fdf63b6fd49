"""The relative links and images of the README and docs/ lead somewhere: the file exists, and a
``#anchor`` names one of its headings (GitHub's rule for heading anchors)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted(ROOT.glob("freeomnimvs_ros/**/*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")  # [text](target) and ![alt](image)
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def heading_anchors(markdown: str) -> set[str]:
    """GitHub's anchors of a file's headings: lower case, punctuation dropped (hyphens and
    underscores kept), spaces to hyphens; a repeated heading gets -1, -2, ..."""
    anchors: set[str] = set()
    for line in FENCE.sub("", markdown).splitlines():
        match = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not match:
            continue
        slug = re.sub(r"[^\w\- ]", "", match.group(1).lower()).replace(" ", "-")
        candidate, n = slug, 0
        while candidate in anchors:
            n += 1
            candidate = f"{slug}-{n}"
        anchors.add(candidate)
    return anchors


def test_heading_anchors_follow_githubs_rule():
    text = "# A `code` title (x)\n## Managed (lifecycle) node: `depth_lifecycle_node`\n## Again\n## Again\n"
    assert heading_anchors(text) == {"a-code-title-x", "managed-lifecycle-node-depth_lifecycle_node", "again",
                                     "again-1"}


def broken_links(doc: Path) -> list[str]:
    """The relative links of ``doc`` whose file or heading anchor does not exist."""
    broken = []
    for target in LINK.findall(FENCE.sub("", doc.read_text())):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        linked = (doc.parent / path_part).resolve() if path_part else doc
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in heading_anchors(linked.read_text()):
            broken.append(f"{target}: no heading with that anchor in {linked.name}")
    return broken


def test_broken_links_are_found(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n## A section\n")
    doc = tmp_path / "doc.md"
    doc.write_text("[ok](other.md) [ok](other.md#a-section) [ok](#here) [web](https://example.com/x.md)\n"
                   "# Here\n[gone](missing.md) [bad](other.md#no-such) ![img](pic.png)\n"
                   "```\n[in code](nowhere.md)\n```\n")
    assert broken_links(doc) == ["missing.md: no such file", "other.md#no-such: no heading with that anchor in other.md",
                                 "pic.png: no such file"]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc):
    broken = broken_links(doc)
    assert not broken, f"{doc.relative_to(ROOT)}: " + "; ".join(broken)
