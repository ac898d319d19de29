"""The user documentation: size, links, and text that describes the software, not its making."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# labels of numbered work periods and numbered adapter runs, and diary phrases
HISTORY = re.compile(r"\bsessions? \d|\bruns? \d\b|\brun-\d\b|time ran out|ran out of time|work period|"
                     r"no GPU was lent|the machine we had", re.IGNORECASE)


def _documents() -> list[Path]:
    files = [README, *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "src").rglob("*.md")),
             *sorted((ROOT / "src").rglob("*.py")), *sorted((ROOT / "benchmarks").glob("*.py")),
             *sorted((ROOT / "tests").glob("*.py"))]
    # this file holds the pattern itself
    return [f for f in files if f.is_file() and f.resolve() != Path(__file__).resolve()]


def test_readme_is_short_user_documentation():
    text = README.read_text(encoding="utf-8")
    assert len(text) <= 15_000, f"README.md has {len(text)} characters (at most 15,000)"
    for heading in ("## Set up", "## Usage", "## Backends", "## Configuration", "## Results", "## Limits", "## Links"):
        assert heading in text, f"README.md lacks the section {heading!r}"
    assert "dvvln demo" in text and "python -m pytest" in text


def test_readme_links_resolve():
    text = README.read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)#\s]+)\)", text)
    assert links, "README.md has no relative links"
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert not missing, f"README.md links to missing files: {missing}"


def test_no_tracked_text_tells_its_own_history():
    hits = []
    for path in _documents():
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if HISTORY.search(line) and "/tmp/ray/session" not in line:
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:100]}")
    assert not hits, "history of the project's making:\n" + "\n".join(hits)


# The flagged examples are put together from parts (words split too), so this file
# holds none of the phrases it forbids elsewhere.
@pytest.mark.parametrize("line, flagged", [
    (" ".join(["measured in", "ses" + "sion", "6 on an AVX-512 CPU"]), True),
    (" ".join(["run", "7", "beats the heuristic"]), True),
    ("the 4 runs of the study", False),
    ("one run per row", False),
])
def test_history_pattern(line, flagged):
    assert bool(HISTORY.search(line)) is flagged
