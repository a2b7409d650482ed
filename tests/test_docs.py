"""The docs as a reader finds them: every relative link of README, CHANGELOG and docs/*.md resolves
to a file of the repository and, with a #fragment, to a heading of that page (GitHub's anchors)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    out: set[str] = set()
    seen: dict[str, int] = {}
    fenced = False
    for line in page.read_text(encoding="utf-8").splitlines():
        fenced ^= line.startswith("```")
        m = None if fenced else re.match(r"^#+\s+(.*)", line)
        if m:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            out.add(s if n == 0 else f"{s}-{n}")
            seen[s] = n + 1
    return out


def links(page: Path) -> list[tuple[int, str]]:
    out, fenced = [], False
    for i, line in enumerate(page.read_text(encoding="utf-8").splitlines(), start=1):
        fenced ^= line.startswith("```")
        if not fenced:
            out += [(i, t) for t in LINK.findall(line) if not re.match(r"^[a-z]+:", t)]
    return out


def test_slug_is_githubs() -> None:
    assert slug("SQP-RTI: a real-time iteration for the L-MPC") == "sqp-rti-a-real-time-iteration-for-the-l-mpc"
    assert slug("`fleet.api` beside the CLI") == "fleetapi-beside-the-cli"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    broken = []
    for line, target in links(page):
        path, _, fragment = target.partition("#")
        dest = (page.parent / path) if path else page
        if not dest.exists():
            broken.append(f"{page.name}:{line}: no file {target}")
        elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
            broken.append(f"{page.name}:{line}: no heading #{fragment} in {dest.name}")
    assert not broken, "\n".join(broken)


OUTSIDE = re.compile(r"\bSPEC\b(?! ?=)|FIELD[-_]NOTES|DESIGN\.md|STYLE\.md|\.\./shared|\b[Ii]ssue #?\d+")
SOURCES = sorted(ROOT / f for f in subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                                                  check=True).stdout.split()
                 if Path(f).suffix in {".py", ".md", ".toml", ".msg", ".ipynb"} and f != "CHANGELOG.md")


def test_docs_and_sources_cite_only_the_repository():
    """A reader has only the repository: no file cites design notes that live outside it, nor the
    development history by issue number (that history is CHANGELOG.md's, by date)."""
    hits = []
    for p in SOURCES:
        if p == Path(__file__).resolve():
            continue
        for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
            if OUTSIDE.search(line):
                hits.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


TOP = "fleet|vehicle|world|channel|bench|scripts|tests|scenarios|docs"
REPO_PATH = re.compile(rf"(?<![\w/.])((?:{TOP})/[\w/.-]+\.(?:py|toml|msg|md))")


def test_every_repository_path_named_in_docs_and_sources_exists():
    """A module moved is a module renamed everywhere: every repository path a tracked file names
    (``vehicle/control/rti.py``, ``docs/model.md``) is a file of the repository."""
    missing = [f"{p.relative_to(ROOT)}:{n}: {path}" for p in [*SOURCES, ROOT / "README.md"]
               for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
               for path in REPO_PATH.findall(line) if not (ROOT / path).exists()]
    assert not missing, "\n".join(missing)
