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


# pytest-benchmark's own flags: a test using swishbench_stage is a benchmark at collection.
FLAGS_SUITE = '''
def test_stage_deform(swishbench_stage):
    swishbench_stage("deform", backend="numpy", dtype="float64", players=3, mesh="tiny", rounds=3)

def test_plain():
    assert True
'''


def _run_flags_suite(pytester, *flags):
    pytester.makepyfile(test_flags=FLAGS_SUITE)
    return pytester.runpytest("-q", "-p", "no:cacheprovider", *flags)


def _outcomes(result) -> dict:
    """{test name: "passed" or "skipped: <reason>"} of an in-process pytester run."""
    passed, skipped, failed = result.reprec.listoutcomes()
    assert not failed, [r.longreprtext for r in failed]
    out = {r.head_line: "passed" for r in passed}
    out.update({r.head_line: f"skipped: {r.longrepr[2].removeprefix('Skipped: ')}" for r in skipped})
    return out


def test_benchmark_only_runs_stage_benchmarks_and_skips_the_rest(pytester):
    out = _outcomes(_run_flags_suite(pytester, "--benchmark-only"))
    assert out["test_stage_deform"] == "passed"
    assert out["test_plain"] == "skipped: Skipping non-benchmark (--benchmark-only active)."


def test_benchmark_skip_skips_stage_benchmarks(pytester):
    out = _outcomes(_run_flags_suite(pytester, "--benchmark-skip"))
    # skipped at collection, as a benchmark (not later by the `benchmark` fixture's own
    # "Benchmarks are skipped (--benchmark-skip was used).", after the stage's setup)
    assert out["test_stage_deform"] == "skipped: Skipping benchmark (--benchmark-skip active)."
    assert out["test_plain"] == "passed"


def test_benchmark_autosave_writes_history_under_dot_benchmarks(pytester):
    out = _outcomes(_run_flags_suite(pytester, "--benchmark-only", "--benchmark-autosave"))
    assert out["test_stage_deform"] == "passed"
    saved = sorted((pytester.path / ".benchmarks").rglob("*.json"))
    assert len(saved) == 1 and saved[0].name.startswith("0001_")
    data = json.loads(saved[0].read_text())
    assert [b["name"] for b in data["benchmarks"]] == ["test_stage_deform"]
    assert data["benchmarks"][0]["extra_info"]["stage"] == "deform"


def test_benchmark_compare_against_the_autosaved_run(pytester):
    assert _outcomes(_run_flags_suite(pytester, "--benchmark-only", "--benchmark-autosave"))["test_stage_deform"] == "passed"
    result = _run_flags_suite(pytester, "--benchmark-only", "--benchmark-compare")
    assert _outcomes(result)["test_stage_deform"] == "passed"
    result.stderr.fnmatch_lines(["*Comparing against benchmarks from*0001_*.json"])
    # one table of the saved run and this one (rows in order of speed)
    result.stdout.fnmatch_lines(["*benchmark: 2 tests*"])
    result.stdout.fnmatch_lines(["test_stage_deform (0001_*"])
    result.stdout.fnmatch_lines(["test_stage_deform (NOW)*"])


def test_stage_skips_clearly_without_pytest_benchmark(pytester):
    out = _outcomes(_run_flags_suite(pytester, "-p", "no:benchmark"))
    assert out["test_stage_deform"] == "skipped: pytest-benchmark is not installed (pip install pytest-benchmark)"
    assert out["test_plain"] == "passed"
