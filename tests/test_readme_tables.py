"""The README's performance tables are the committed benchmark results, rendered (benchmarks/readme_tables.py)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import readme_tables  # noqa: E402


def test_readme_tables_match_the_committed_results():
    text = (ROOT / "README.md").read_text()
    assert len(readme_tables.BLOCK.findall(text)) >= 2
    assert readme_tables.synced(text) == text, "README tables are stale: run python benchmarks/readme_tables.py"


def test_a_changed_result_makes_the_check_fail(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(ROOT / "benchmarks" / "results", results)
    data = json.loads((results / "paper_table.json").read_text())
    data["results"][0]["roilqr"]["seconds"] *= 2
    (results / "paper_table.json").write_text(json.dumps(data))
    text = (ROOT / "README.md").read_text()
    assert readme_tables.synced(text, results) != text
