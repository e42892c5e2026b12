"""The package's layers (pyproject.toml's import-linter contracts): no import runs back up."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_layers_contracts_hold():
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    r = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def test_the_graph_counts_imports_inside_functions():
    """The commands import the harness only when they run (start-up stays light): the
    contract must see those imports too, or a lazy import could run back up unseen."""
    grimp = pytest.importorskip("grimp")
    graph = grimp.build_graph("swishbench")
    assert graph.direct_import_exists(importer="swishbench.cli.run", imported="swishbench.harness.session")
    source = (ROOT / "swishbench" / "cli" / "run.py").read_text()
    top_level = source.split("\ndef ", 1)[0]
    assert "swishbench.harness.session" not in top_level  # the import found above is a lazy one
