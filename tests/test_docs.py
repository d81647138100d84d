"""The repository's docs stand alone, and what the code cites in them exists.

- No file cites the design document that lived outside the repository: every
  contract the code relies on is stated in docs/ (docs/cli.md, docs/wire.md,
  docs/ARCHITECTURE.md, ...) and cited there.
- Every ``docs/<name>.md`` cited in a source, test, config or doc file exists, and
  every ``docs/<name>.md#anchor`` (and every ``](<name>.md#anchor)`` / ``](#anchor)``
  link inside docs/) names a heading of that file, by GitHub's anchor rule
  (lower case, punctuation dropped, spaces to hyphens, ``-1``, ``-2`` for repeats);
  a section cited by its title (``docs/<name>.md, "Title"`` or ``("Title")``) is
  the start of one of its headings.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: Where the project's own text lives (not .venv, build, caches, generated output).
SCANNED_DIRS = (
    "common",
    "target",
    "host",
    "pipelines",
    "bench",
    "tests",
    "deploy",
    "docs",
    "examples",
)
SCANNED_TOP = ("README.md", "Makefile", "pyproject.toml")
SUFFIXES = {
    ".py",
    ".md",
    ".js",
    ".html",
    ".css",
    ".yaml",
    ".yml",
    ".toml",
    ".json5",
    ".service",
    ".timer",
    ".txt",
    ".cfg",
    ".ini",
    ".sh",
}
SKIP_PARTS = {"__pycache__", "node_modules", ".pytest_cache", "results"}
#: The outside document's file name, split so this file does not cite it itself.
OUTSIDE_DOC = "DESIGN" + ".md"
CITATION = re.compile(r"docs/([A-Za-z0-9_.-]+\.md)(?:#([\w-]+))?")
TITLED = re.compile(r'docs/([A-Za-z0-9_.-]+\.md),? \(?"([^"]{3,80})"')
LOCAL_LINK = re.compile(r"\]\(([A-Za-z0-9_.-]+\.md)?#([\w-]+)\)")


def _text_files() -> list[Path]:
    files = [ROOT / name for name in SCANNED_TOP if (ROOT / name).is_file()]
    for d in SCANNED_DIRS:
        for p in sorted((ROOT / d).rglob("*")):
            if p.is_file() and p.suffix in SUFFIXES and not SKIP_PARTS & set(p.parts):
                files.append(p)
    return files


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading's text."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


@cache
def headings(doc: Path) -> tuple[str, ...]:
    """The text of a markdown file's headings (code blocks skipped)."""
    out = []
    fenced = False
    for line in doc.read_text(encoding="utf-8").splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        m = None if fenced else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            out.append(m.group(1))
    return tuple(out)


@cache
def anchors(doc: Path) -> frozenset[str]:
    """The anchors GitHub gives a markdown file's headings."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    for heading in headings(doc):
        base = _slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return frozenset(out)


def _titled(doc: Path, title: str) -> bool:
    want = title.replace("`", "").lower()
    return any(h.replace("`", "").lower().startswith(want) for h in headings(doc))


def test_slug_follows_githubs_rule():
    assert _slug("The `--json` object") == "the---json-object"
    assert _slug("`lsctl analyze decrement`: the headline frequency") == (
        "lsctl-analyze-decrement-the-headline-frequency"
    )
    assert _slug("Host (host/)") == "host-host"


def test_no_file_cites_the_outside_design_document():
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in _text_files()
        for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
        if OUTSIDE_DOC in line
    ]
    assert not hits, f"cite docs/ instead of {OUTSIDE_DOC}: {hits}"


def _citations() -> list[tuple[str, str, str | None, str | None]]:
    """(where, docs file, anchor or None, quoted section title or None) per citation."""
    out = []
    for p in _text_files():
        text = p.read_text(encoding="utf-8", errors="replace")
        for i, line in enumerate(text.splitlines(), 1):
            where = f"{p.relative_to(ROOT)}:{i}"
            for m in CITATION.finditer(line):
                out.append((where, m.group(1), m.group(2), None))
            for m in TITLED.finditer(line):
                out.append((where, m.group(1), None, m.group(2)))
            if p.suffix == ".md" and p.parent == DOCS:
                for m in LOCAL_LINK.finditer(line):
                    out.append((where, m.group(1) or p.name, m.group(2), None))
    return out


def test_the_scan_finds_the_citations():
    # a regression guard on the scan itself: the code cites docs/ in many places
    found = _citations()
    assert {"cli.md", "wire.md", "ARCHITECTURE.md", "target.md"} <= {c[1] for c in found}
    assert any(c[3] == "E-stop without the token" for c in found)


def test_cited_docs_and_sections_exist():
    bad = []
    for where, name, anchor, title in _citations():
        doc = DOCS / name
        if not doc.is_file():
            bad.append(f"{where}: docs/{name} does not exist")
        elif anchor is not None and anchor not in anchors(doc):
            bad.append(f"{where}: docs/{name} has no section #{anchor}")
        elif title is not None and not _titled(doc, title):
            bad.append(f"{where}: docs/{name} has no section titled {title!r}")
    assert not bad, "\n".join(bad)
