"""The README and docs/ stay short, linked and free of tracker references.

* README.md is at most 150 lines;
* every relative Markdown link in README.md and docs/*.md points to a file that exists (and, for links
  into a Markdown file, to a heading that exists there);
* no prose or comment names a tracker issue (the word "issue" and a number) or a section of a design
  document that is not in the repository (DESIGN, a section sign and a number): say what the rule or
  target is instead.  RFC and paper sections are fine.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
MARKDOWN = [README, *DOCS]
# The project's Python: every top-level package folder, the benchmarks and the tests.
PY_DIRS = [
    "contract",
    "maps",
    "model",
    "client",
    "server",
    "sim",
    "evaluation",
    "training",
    "interop",
    "benchmarks",
    "tests",
]
# One group per top-level folder, and per subfolder of tests/ (each has its owner); "tests" is its own files.
PY_GROUPS = [d for d in PY_DIRS if d != "tests"] + ["tests"]
PY_GROUPS += sorted(f"tests/{p.name}" for p in (REPO / "tests").iterdir() if p.is_dir() and any(p.rglob("*.py")))

MAX_README_LINES = 150
# [text](target) and ![alt](target); the target ends at whitespace or ")"; an optional "title" follows.
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
TRACKER = [
    re.compile(r"\bissues?\s+#?\d+", re.IGNORECASE),  # the word and a number, "#" or not, any case
    re.compile(r"\bDESIGN(?:\.md|\s*§)"),  # the design document's name, or it and a section sign
]


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def _prose(text: str) -> str:
    """The text outside fenced code blocks and inline code spans (where links are not links)."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            out.append("")
            continue
        out.append("" if fenced else re.sub(r"`[^`\n]*`", "``", line))
    return "\n".join(out)


def links(path: Path) -> list[str]:
    return LINK.findall(_prose(path.read_text(encoding="utf-8")))


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).strip().lower()
    text = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LNM")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _headings(path.read_text(encoding="utf-8")):
        slug = _slug(line)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _headings(text: str) -> list[str]:
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced and (m := re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)):
            out.append(m.group(1))
    return out


def broken_links(path: Path) -> list[str]:
    """The relative links of ``path`` whose file (or heading, for a Markdown target) does not exist."""
    bad = []
    for target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE) or target.startswith("//"):
            continue  # http:, https:, mailto: ...
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            bad.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor.lower() not in anchors(dest):
            bad.append(f"{target} (no such heading)")
    return bad


def tracker_words(path: Path) -> list[str]:
    hits = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        for pattern in TRACKER:
            if m := pattern.search(line):
                hits.append(f"{_rel(path)}:{n}: {m.group(0)!r}")
    return hits


def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines (at most {MAX_README_LINES})"


@pytest.mark.parametrize("path", MARKDOWN, ids=_rel)
def test_relative_links_resolve(path: Path):
    assert broken_links(path) == [], f"{_rel(path)}: broken links"


@pytest.mark.parametrize("path", MARKDOWN, ids=_rel)
def test_no_tracker_words_in_docs(path: Path):
    assert tracker_words(path) == []


def _python_files(group: str) -> list[Path]:
    folder = REPO / group
    if group == "tests":
        return sorted(folder.glob("*.py"))
    return sorted(folder.rglob("*.py"))


@pytest.mark.parametrize("group", PY_GROUPS)
def test_no_tracker_words_in_code(group: str):
    hits = [hit for path in _python_files(group) for hit in tracker_words(path)]
    assert hits == [], "name the rule or target instead:\n" + "\n".join(hits)


def test_link_checker_finds_what_is_broken(tmp_path: Path):
    (tmp_path / "there.md").write_text("# A heading, with `code`\n\n## Measured (B1)\n")
    doc = tmp_path / "doc.md"
    doc.write_text(
        "[ok](there.md) [ok](there.md#a-heading-with-code) [ok](there.md#measured-b1) [web](https://x.org/y)\n"
        "[gone](missing.md) [bad anchor](there.md#nowhere) `[in code](nope.md)`\n"
        "```\n[in a fence](nope.md)\n```\n"
    )
    assert broken_links(doc) == ["missing.md (no such file)", "there.md#nowhere (no such heading)"]


def test_tracker_pattern():
    issue, design = "issue", "DESIGN"  # apart from their numbers, so that this file passes its own test
    doc_lines = [f"see {issue} 8", f"{issue.title()} 13's tables", f"{issue}s #4", f"({design} §2)", f"{design}.md"]
    doc_lines += ["RFC 9110 §8.8.3", "paper §3", "tissue 3"]
    hits = [line for line in doc_lines if any(p.search(line) for p in TRACKER)]
    assert hits == doc_lines[:5]
