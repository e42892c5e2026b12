"""swishbench's pytest-benchmark plugin, run inside pytest: its fixture times a stage with
the runtime's own timer and writes per-player microseconds into extra_info; the JSON is
read by `swishbench compare`."""

import json

import pytest

pytest_plugins = ["pytester"]
pytest.importorskip("pytest_benchmark")

SUITE = '''
def test_deform(swishbench_stage):
    info = swishbench_stage("deform", backend="numpy", dtype="float64", players=3, mesh="tiny", rounds=5)
    assert info["per_player_us"] > 0

def test_frame(swishbench_stage):
    swishbench_stage("frame", backend="numba", dtype="float32", players=3, mesh="tiny", rounds=5)

def test_missing_dtype_skips(swishbench_stage):
    swishbench_stage("deform", backend="numba", dtype="float16", players=3, mesh="tiny")
'''


def test_plugin_writes_pytest_benchmark_json_with_per_player_us(pytester, tmp_path):
    pytester.makepyfile(test_suite=SUITE)
    out = tmp_path / "bench.json"
    result = pytester.runpytest("-q", f"--benchmark-json={out}", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=2, skipped=1)
    data = json.loads(out.read_text())
    infos = {b["name"]: b["extra_info"] for b in data["benchmarks"]}
    deform = infos["test_deform"]
    assert deform["column"] == "numpy:cpu" and deform["stage"] == "deform" and deform["players"] == 3
    assert deform["per_player_us"] > 0 and deform["timer"] == "wall" and deform["allocations_bytes"] > 0
    assert deform["positions_max_error_mm"] < 1e-6  # float64 against float64
    assert infos["test_frame"]["weights_rel_error"] < 1e-3
    from swishbench.harness.records.reader import load
    from swishbench.harness.stats.compare import compare

    r = load(out)
    assert ("numpy:cpu", "deform") in r.samples and len(r.samples[("numpy:cpu", "deform")]) == 5
    assert compare(r, r).steps
