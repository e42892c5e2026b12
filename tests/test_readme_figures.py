"""The README's figures of record are generated from results/: regenerate and compare."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_table_of_figures_of_record_is_the_one_results_generate(tmp_path):
    cli = [sys.executable, "-m", "swishbench"]
    store = tmp_path / "s.sqlite"
    subprocess.run(cli + ["record", "results", "--store", str(store)], cwd=ROOT, check=True, capture_output=True)
    table = subprocess.run(cli + ["history", "table", str(store)], cwd=ROOT, check=True, capture_output=True,
                           text=True).stdout.strip()
    block = re.search(r"<!-- figures-of-record:begin[^>]*-->\n(.*?)\n<!-- figures-of-record:end -->",
                      (ROOT / "README.md").read_text(), re.S)
    assert block, "README.md has no generated figures-of-record block"
    assert table.count("\n") >= 3  # a header, its rule and rows: results/ holds identified runs
    assert block.group(1).strip() == table, ("README.md's figures of record differ from what results/ generate: "
                                             "regenerate them with `swishbench history table`")


def test_the_guide_tables_of_the_gate_study_are_its_records():
    record = ROOT / "results" / "gate_study_dev-zen5-2core" / "table.md"
    block = re.search(r"<!-- gate-study:begin[^>]*-->\n(.*?)\n?<!-- gate-study:end -->",
                      (ROOT / "docs" / "guide" / "compare-and-gate.md").read_text(), re.S)
    assert block, "docs/guide/compare-and-gate.md has no generated gate-study block"
    assert block.group(1).strip() == record.read_text().strip(), (
        "the guide's gate-study tables differ from results/gate_study_dev-zen5-2core/table.md: copy them over")
