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
