"""The docs' performance tables are the committed benchmark results, rendered (benchmarks/readme_tables.py)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))  # readme_tables is a script there, not a package

import _table_format as fmt  # noqa: E402
import readme_tables  # noqa: E402

#: Every table docs/performance.md must carry generated.
GENERATED = {
    "paper_table",
    "peer_lbfgs",
    "limits",
    "simulator",
    "compile_cost",
    "large_problem",
    "default_problems",
    "store_overhead",
    "scaling",
    "checkpoint_cost",
    "control",
}


def _performance() -> str:
    return readme_tables.PERFORMANCE.read_text()


def _doubled(x: Any) -> Any:
    """Every float in a result file times two (ints, strings and flags kept), so every measured figure moves."""
    if isinstance(x, dict):
        return {k: _doubled(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_doubled(v) for v in x]
    return 2 * x if isinstance(x, float) else x


@pytest.mark.parametrize("page", readme_tables.pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_pages_tables_match_the_committed_results(page):
    text = page.read_text()
    assert readme_tables.synced(text) == text, f"{page.name}: tables are stale: run python benchmarks/readme_tables.py"


def test_every_measured_table_is_a_generated_block():
    names = [m.group("name") for m in readme_tables.BLOCK.finditer(_performance())]
    assert len(names) == len(set(names)), names
    assert GENERATED <= set(names) <= set(readme_tables.RENDERERS), names
    elsewhere = [p for p in readme_tables.pages() if p != readme_tables.PERFORMANCE]
    assert not [p.name for p in elsewhere if readme_tables.BLOCK.search(p.read_text())]


def test_the_check_passes_and_fails_as_the_pages_do(tmp_path, capsys):
    assert readme_tables.main(["--check"]) == 0
    results = tmp_path / "results"
    shutil.copytree(ROOT / "benchmarks" / "results", results)
    data = json.loads((results / "paper_table.json").read_text())
    data["results"][0]["roilqr"]["seconds"] *= 2
    (results / "paper_table.json").write_text(json.dumps(data))
    text = _performance()
    assert readme_tables.synced(text, results) != text


@pytest.mark.parametrize("name", sorted(GENERATED))
def test_each_table_follows_its_result_file(tmp_path, name):
    stem, _ = readme_tables.RENDERERS[name]
    results = tmp_path / "results"
    results.mkdir()
    source = ROOT / "benchmarks" / "results" / f"{stem}.json"
    before = readme_tables.render(name)
    (results / f"{stem}.json").write_text(json.dumps(_doubled(json.loads(source.read_text()))))
    after = readme_tables.render(name, results)
    changed = [(a, b) for a, b in zip(before.splitlines(), after.splitlines(), strict=True) if a != b]
    assert len(changed) >= 2, f"{name}: doubling the measurements in {stem}.json moved only {changed}"


def test_number_formats_round_as_the_tables_show():
    assert fmt.sig(129.7035) == "130"
    assert fmt.sig(42.887) == "42.9"
    assert fmt.sig(0.170731) == "0.171"
    assert fmt.sig(0.2802, 2) == "0.28"
    assert fmt.integer(3119267.45) == "3 119 267"
    assert fmt.mcell(1681.2e6) == "1 680"
    assert fmt.mcell(2031.4e6) == "2 030"
    assert fmt.mcell(26.9e6) == "27"
    assert fmt.span([0.0305, 0.0345], lambda x: f"{x:.2f}") == "0.03"
    assert fmt.span([0.5148, 0.783], lambda x: f"{x:.2f}") == "0.51–0.78"
