"""The README's figures of record are generated from results/: regenerate and compare."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_the_methodology_table_of_the_history_step_study_is_its_record():
    import json

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import history_steps

    record = json.loads((ROOT / "results" / "history_steps_dev-zen5-2core.json").read_text())
    block = re.search(r"<!-- history-steps:begin[^>]*-->\n(.*?)\n?<!-- history-steps:end -->",
                      (ROOT / "docs" / "dev" / "methodology.md").read_text(), re.S)
    assert block, "docs/dev/methodology.md has no generated history-steps block"
    assert block.group(1).strip() == history_steps.table(record), (
        "docs/dev/methodology.md's step-study table differs from results/history_steps_dev-zen5-2core.json: "
        "regenerate it with history_steps.table")


def test_the_first_use_table_is_the_one_the_records_generate():
    table = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "first_use.py"), "--table", str(ROOT / "results")],
                           check=True, capture_output=True, text=True).stdout.strip()
    block = re.search(r"<!-- first-use:begin[^>]*-->\n(.*?)\n?<!-- first-use:end -->",
                      (ROOT / "docs" / "index.md").read_text(), re.S)
    assert block, "docs/index.md has no generated first-use block"
    assert table.count("\n") >= 2 and block.group(1).strip() == table, (
        "docs/index.md's first-use table differs from results/first_use_*.json: regenerate it with "
        "python benchmarks/first_use.py --table results")


def _generated(doc: str, block: str) -> str:
    """The text between ``<!-- block:begin ... -->`` and ``<!-- block:end -->`` of ``doc``."""
    found = re.search(rf"<!-- {block}:begin[^>]*-->\n(.*?)\n?<!-- {block}:end -->", (ROOT / doc).read_text(), re.S)
    assert found, f"{doc} has no generated {block} block"
    return found.group(1).strip()


def _record(name: str) -> dict:
    import json

    return json.loads((ROOT / "results" / name).read_text())


@pytest.mark.parametrize("block, record", [("learning-curve", "learning_curve_quick_dev-zen5-2core.json"),
                                           ("learning-curve-production", "learning_curve_production_dev-zen5-2core.json")])
def test_the_learning_guide_curves_are_their_records(block, record):
    from swishbench.harness.report.learning_curve_report import markdown_table

    assert _generated("docs/guide/learning.md", block) == markdown_table(_record(record)).strip(), (
        f"docs/guide/learning.md's {block} block differs from results/{record}: "
        "regenerate it with harness.report.learning_curve_report.markdown_table")


def test_the_learning_guide_active_comparison_is_its_record():
    from swishbench.harness.report.learning_curve_report import active_markdown

    record = _record("active_poses_quick_dev-zen5-2core.json")
    assert _generated("docs/guide/learning.md", "active-poses") == active_markdown(record).strip()


def test_the_learning_guide_bake_floor_is_its_record():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bake_floor

    record = _record("bake_floor_quick_dev-zen5-2core.json")
    assert _generated("docs/guide/learning.md", "bake-floor") == bake_floor.table(record).strip()


def test_the_learning_guide_model_study_is_its_record():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import model_study

    record = _record("model_study_quick_dev-zen5-2core.json")
    assert _generated("docs/guide/learning.md", "model-study") == model_study.table(record).strip()


def test_the_bake_guide_target_tasks_are_their_record():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bake_targets

    record = _record("bake_targets_dev-zen5-2core.json")
    assert _generated("docs/guide/bake.md", "bake-targets") == bake_targets.table(record).strip(), (
        "docs/guide/bake.md's bake-targets block differs from results/bake_targets_dev-zen5-2core.json: "
        "regenerate it with benchmarks/bake_targets.py's table()")
