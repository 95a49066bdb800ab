"""Every committed result is in the index: each Markdown file under ``results/`` (folders included) is linked
from ``results/README.md``, and every link there names a file that exists."""

from __future__ import annotations

import re
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"
LINK = re.compile(r"\]\(([^)#\s]+)\)")


def _links() -> set[str]:
    return set(LINK.findall((RESULTS / "README.md").read_text()))


def test_every_results_file_is_indexed() -> None:
    links = _links()
    files = {p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*.md") if p.name != "README.md"}
    unindexed = sorted(f for f in files if f not in links and f.split("/")[0] + "/" not in links)
    assert not unindexed, f"results/README.md does not link {unindexed}: add a row with its command"


def test_every_index_link_exists() -> None:
    missing = sorted(
        link for link in _links() if not link.startswith("http") and not (RESULTS / link).exists()
    )
    assert not missing, f"results/README.md links files that do not exist: {missing}"
