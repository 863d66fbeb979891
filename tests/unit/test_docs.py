"""The README and the docs: the README a user's guide (short, no commit hashes), every link of the
README and the docs resolving (files and headings), and every benchmark with a results file stamped
with its commit, date, machine and command."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PAGES = [REPO / "README.md", REPO / "deploy" / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")
HASH = re.compile(r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b")
# the stamp, the results file's first paragraph: what it names
STAMP = {"measured": re.compile(r"^Measured "), "commit": HASH, "date": re.compile(r"\b\d{4}-\d{2}-\d{2}\b"),
         "machine": re.compile(r"\d+ CPUs"), "command": re.compile(r"`[^`]*(benchmarks/\w+\.py|scripts/\w+\.sh)[^`]*`")}


def anchors(page: Path) -> set[str]:
    """GitHub's anchors of the headings of ``page``: lower case, punctuation dropped, spaces as hyphens."""
    return {re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower()).replace(" ", "-")
            for line in page.read_text().splitlines() if line.startswith("#")}


def test_the_readme_is_a_short_users_guide():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    assert not HASH.findall(text), HASH.findall(text)
    assert "bash scripts/demo.sh" in text and "bash scripts/test.sh" in text


def test_every_link_resolves():
    broken = []
    for page in PAGES:
        for target in LINK.findall(page.read_text()):
            if target.startswith(("http://", "https://", "mailto:")):
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists() or (anchor and file.suffix == ".md" and anchor not in anchors(file)):
                broken.append(f"{page.relative_to(REPO)}: {target}")
    assert broken == []


def test_every_benchmark_has_a_stamped_results_file():
    results = sorted((REPO / "benchmarks" / "results").glob("*.md"))
    for script in (REPO / "benchmarks").glob("*.py"):
        assert any(r.stem.startswith(script.stem) for r in results), script.name
    for r in results:
        stamp = r.read_text().split("\n\n")[0]
        assert [k for k, pattern in STAMP.items() if not pattern.search(stamp)] == [], (r.name, stamp[:200])
