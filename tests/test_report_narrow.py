"""`swishbench run` at 80 columns: no cell wraps or is cut, equal figures folded into one line."""

from __future__ import annotations

import glob
import json
from pathlib import Path

import pytest
from rich.console import Console

from swishbench.harness.report import narrow
from swishbench.harness.report.run_report import memory_table, terminal

ROOT = Path(__file__).resolve().parents[1]
RUNS = sorted(p for p in glob.glob(str(ROOT / "results" / "**" / "run_*.json"), recursive=True)
              if json.loads(Path(p).read_text()).get("schema") == "swishbench.run/2")


def _lines(renderable, width: int) -> list[str]:
    console = Console(width=width, color_system=None, record=True, file=open("/dev/null", "w"))
    console.print(renderable)
    return console.export_text().splitlines()


@pytest.mark.parametrize("path", RUNS, ids=[Path(p).name for p in RUNS])
def test_every_recorded_run_fits_80_columns_without_a_wrapped_or_cut_cell(path):
    result = json.loads(Path(path).read_text())
    tables = [*narrow.cost_tables(result, 80), narrow.facts_table(result, 80), memory_table(result, short=True)]
    for table in tables:
        at80, wide = _lines(table, 80), _lines(table, 1000)
        assert len(at80) == len(wide), f"{table.title}: a cell wraps at 80 columns"
        assert max(map(len, at80)) <= 80 and not any("…" in line for line in at80), f"{table.title}: cut"
    for part in terminal(result, 80).renderables:  # the layout chosen at 80 columns
        if not isinstance(part, str):
            assert len(_lines(part, 80)) == len(_lines(part, 1000)), f"{getattr(part, 'title', part)} wraps"


def test_figures_all_columns_agree_on_are_one_line_and_differing_ones_a_line_a_group():
    result = json.loads((ROOT / "results" / "run_default_dev-zen5-2core.json").read_text())
    text = "\n".join(_lines(narrow.facts_table(result, 80), 80))
    assert text.count("vertex RMSE mm") == 1 and "1.94 [1.6, 2.27] (all)" in text  # one model: one figure
    assert "numba, torch, warp, example" in text  # the float32 columns' equal allocations, grouped
    b0 = result["backends"][0]
    b0["accuracy"]["vertex_rmse_mm"] += 1.0  # one column differs: it gets its own line
    text = "\n".join(_lines(narrow.facts_table(result, 80), 80))
    assert "2.94 [1.6, 2.27]" in text and "(all)" not in text.split("vertex RMSE")[1].split("\n")[0]
