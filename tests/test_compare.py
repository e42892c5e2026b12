"""`swishbench compare`: verdicts on synthetic samples, accuracy beside speed, accepted
regressions, the calibration normalisation, and bad input (exit 2, a clear message)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from swishbench.cli import app
from swishbench.harness.records.reader import load
from swishbench.harness.stats import compare as cmp_mod

MACHINE = {"cpu": "Test CPU", "usable_cores": 2, "gpu": None, "calibration_us": 1000.0}


def run_json(path, samples: dict, scene="s", machine=None, accuracy=None, schema="swishbench.run/2"):
    """A minimal swishbench.run/2 file: samples {(column, step): [us, ...]}."""
    columns = {}
    for (column, step), values in samples.items():
        columns.setdefault(column, []).append({
            "stage": step, "device": "cpu", "players": 10, "per_player_us": float(np.median(values)) / 10,
            "median_us": float(np.median(values)), "iqr_us": 0.0, "p95_us": 0.0,
            **({"samples_us": {"device": list(map(float, values))}} if schema.endswith("/2") else {})})
    data = {"schema": schema, "machine": machine or MACHINE, "scene": {"name": scene, "players": 10, "assets": []},
            "backends": [{"name": c, "device": "cpu", "stages": st, "allocations": [], "compile_s": 0.0,
                          "accuracy": (accuracy or {}).get(c, {"vertex_rmse_mm": 1.0, "vertex_max_mm": 5.0,
                                                               "normal_mean_deg": 1.0})}
                         for c, st in columns.items()]}
    path.write_text(json.dumps(data))
    return path


def noise(rng, n=60, scale=100.0, kind="normal"):
    if kind == "heavy":  # a Student-t of 2 degrees of freedom: rare huge outliers
        return scale * (1.0 + 0.03 * np.abs(rng.standard_t(2, n)))
    return scale * (1.0 + 0.03 * rng.standard_normal(n))


def test_identical_samples_are_unchanged(tmp_path):
    rng = np.random.default_rng(0)
    s = {("numba:cpu", "deform"): noise(rng)}
    cmp = cmp_mod.compare(load(run_json(tmp_path / "a.json", s)), load(run_json(tmp_path / "b.json", s)))
    (row,) = cmp.steps
    assert row.verdict == "unchanged" and row.ratio == pytest.approx(1.0) and cmp.exit_code() == 0


def test_a_30_percent_shift_is_slower_and_exits_1(tmp_path):
    rng = np.random.default_rng(1)
    base = run_json(tmp_path / "a.json", {("numba:cpu", "deform"): noise(rng)})
    new = run_json(tmp_path / "b.json", {("numba:cpu", "deform"): 1.3 * noise(rng)})
    result = CliRunner().invoke(app, ["compare", str(base), str(new), "--markdown", str(tmp_path / "r.md")])
    assert result.exit_code == 1, result.output
    assert "SLOWER" in result.output and "1 regression" in result.output
    assert "| numba:cpu | deform |" in (tmp_path / "r.md").read_text()
    faster = CliRunner().invoke(app, ["compare", str(new), str(base)])
    assert faster.exit_code == 0 and "faster" in faster.output


def test_heavy_tailed_noise_without_a_shift_is_not_slower(tmp_path):
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        a = load(run_json(tmp_path / "a.json", {("c", "s"): noise(rng, kind="heavy")}))
        b = load(run_json(tmp_path / "b.json", {("c", "s"): noise(rng, kind="heavy")}))
        assert cmp_mod.compare(a, b).steps[0].verdict != "slower"


def test_too_few_samples_are_inconclusive_with_a_clear_message(tmp_path):
    a = load(run_json(tmp_path / "a.json", {("c", "s"): [100.0, 101.0, 99.0]}))
    b = load(run_json(tmp_path / "b.json", {("c", "s"): [150.0, 151.0, 149.0]}))
    (row,) = cmp_mod.compare(a, b).steps
    assert row.verdict == "inconclusive" and "too few samples" in row.why
    v1 = load(run_json(tmp_path / "v1.json", {("c", "s"): [100.0]}, schema="swishbench.run/1"))
    cmp = cmp_mod.compare(v1, a)
    assert cmp.steps[0].verdict == "inconclusive" and any("medians only" in w for w in cmp.warnings)


def test_accuracy_is_gated_beside_speed_and_accepted_entries_pass(tmp_path):
    rng = np.random.default_rng(2)
    s = {("numba:cpu", "deform"): noise(rng)}
    base = run_json(tmp_path / "a.json", s)
    worse = run_json(tmp_path / "b.json", s, accuracy={"numba:cpu": {"vertex_rmse_mm": 1.5, "normal_mean_deg": 1.0}})
    result = CliRunner().invoke(app, ["compare", str(base), str(worse)])
    assert result.exit_code == 1 and "vertex_rmse_mm" in result.output  # a planted 0.5 mm loss is caught
    accepted = tmp_path / "accepted.toml"
    accepted.write_text('[[accepted]]\nbackend = "numba:cpu"\nstage = "vertex_rmse_mm"\nmax_delta = 0.6\n'
                        'what = "smaller basis"\nwhy = "memory budget"\n')
    ok = CliRunner().invoke(app, ["compare", str(base), str(worse), "--accepted", str(accepted)])
    assert ok.exit_code == 0 and "accepted" in ok.output


def test_other_machines_are_flagged_and_normalised_by_the_calibration(tmp_path):
    rng = np.random.default_rng(3)
    values = noise(rng)
    base = load(run_json(tmp_path / "a.json", {("c", "s"): values}))
    slow_machine = dict(MACHINE, cpu="Slower CPU", calibration_us=1500.0)
    new = load(run_json(tmp_path / "b.json", {("c", "s"): 1.5 * values}, machine=slow_machine))
    raw = cmp_mod.compare(base, new)
    assert raw.steps[0].verdict == "slower" and any("machines differ" in w for w in raw.warnings)
    norm = cmp_mod.compare(base, new, normalize=True)
    assert norm.steps[0].verdict == "unchanged" and norm.normalized_by == pytest.approx(1.5)


def test_bad_input_is_a_clear_error_with_exit_2(tmp_path):
    rng = np.random.default_rng(4)
    good = run_json(tmp_path / "a.json", {("c", "s"): noise(rng)})
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "swishbench.sweep/1"}))
    for args, text in (([str(good), str(other)], "not a swishbench run result"),
                       ([str(good), str(tmp_path / "missing.json")], "cannot read"),
                       ([str(good), str(run_json(tmp_path / "b.json", {("c", "s"): noise(rng)}, scene="t"))],
                        "compare one scene"),
                       ([str(good), str(good), "--threshold", "ten"], "--threshold")):
        import sys

        from swishbench.cli import main

        argv, sys.argv = sys.argv, ["swishbench", "compare", *args]
        try:
            with pytest.raises(SystemExit) as e:
                main()
        finally:
            sys.argv = argv
        assert e.value.code == 2, (args, text)


def test_pytest_benchmark_json_is_read(tmp_path):
    data = {"machine_info": {"cpu": {"brand_raw": "Test CPU", "count": 2}}, "benchmarks": [
        {"name": "test_stage[numba-cpu-deform]", "fullname": "x", "stats": {"median": 1e-4, "data": list(1e-4 + 1e-6 * np.arange(10))},
         "extra_info": {"column": "numba:cpu", "stage": "deform", "players": 93, "per_player_us": 1.07}}]}
    path = tmp_path / "pb.json"
    path.write_text(json.dumps(data))
    r = load(path)
    assert r.kind == "pytest-benchmark" and r.samples[("numba:cpu", "deform")][0] == pytest.approx(100.0)
    assert cmp_mod.compare(r, r).steps[0].verdict == "unchanged"


def test_a_process_offset_is_not_a_regression_when_pairs_come_in_blocks():
    """Each block (one pair of worker processes) carries its own offset for its life: taken
    pair by pair, 8 blocks x 5 pairs with one slow head process read as a significant
    slowdown; taken by block, the interval is wide and the verdict is not "slower"."""
    from swishbench.harness.stats.compare import paired_ratio, verdict

    rng = np.random.default_rng(3)
    blocks = np.repeat(np.arange(8), 5)
    offset = np.exp(rng.normal(0.0, 0.2, 8))[blocks]  # per-process luck, no change in the code
    offset[blocks == 0] *= 1.5  # one unlucky head process, as measured on the dev VM
    base = rng.lognormal(np.log(100.0), 0.05, 40)
    new = base * offset * rng.lognormal(0.0, 0.05, 40)
    by_pair = paired_ratio(base, new)
    by_block = paired_ratio(base, new, blocks=blocks)
    assert by_block[1][1] - by_block[1][0] > by_pair[1][1] - by_pair[1][0]
    assert verdict(*by_block, 0.05, 0.01, 40, 40)[0] != "slower"


def test_two_cpus_of_one_name_are_told_apart_by_their_identity(tmp_path):
    """A VM that names its CPU only "AMD EPYC" gave a Zen 3 (AVX2) one day and a Zen 5
    (AVX-512) another: the family, model and SIMD width tell them apart; a result that
    recorded no identity (older files) is not flagged for the lack."""
    rng = np.random.default_rng(5)
    values = noise(rng)
    zen3 = dict(MACHINE, cpu="AMD EPYC", cpu_id={"vendor": "AuthenticAMD", "family": 25, "model": 1, "simd": "avx2"})
    zen5 = dict(MACHINE, cpu="AMD EPYC", cpu_id={"vendor": "AuthenticAMD", "family": 26, "model": 2, "simd": "avx512f"})
    older = dict(MACHINE, cpu="AMD EPYC")
    a = load(run_json(tmp_path / "a.json", {("c", "s"): values}, machine=zen3))
    b = load(run_json(tmp_path / "b.json", {("c", "s"): values}, machine=zen5))
    c = load(run_json(tmp_path / "c.json", {("c", "s"): values}, machine=older))
    warned = [w for w in cmp_mod.compare(a, b).warnings if "machines differ" in w]
    assert len(warned) == 1 and "cpu_family 25 (base) / 26 (new)" in warned[0] and "avx512f" in warned[0]
    assert not any("machines differ" in w for w in cmp_mod.compare(a, c).warnings)
    assert not any("machines differ" in w for w in cmp_mod.compare(a, a).warnings)


def test_this_machine_names_its_cpu_family_simd_and_caches():
    import sys

    from swishbench.machine import cpu_identity, cpu_label

    ident = cpu_identity()
    if ident is None:
        pytest.skip("no /proc/cpuinfo here")
    assert ident["simd"] in ("avx512f", "avx2", "avx", "sse4_2", "asimd", None)
    if sys.platform == "linux" and ident["vendor"] in ("GenuineIntel", "AuthenticAMD"):
        assert isinstance(ident["family"], int) and isinstance(ident["model"], int)
    from pathlib import Path

    if Path("/sys/devices/system/cpu/cpu0/cache/index2/size").is_file():
        assert ident["l2_kib"] > 0  # read from sysfs where it is there
    label = cpu_label({"cpu": "X", "cpu_id": ident})
    assert label.startswith("X") and (ident["simd"] or "") in label
    assert cpu_label({"cpu": "X"}) == "X"
    small = cpu_label({"cpu": "X", "cpu_id": {"family": 6, "model": 1, "simd": "avx2", "l2_kib": 256, "l3_kib": 768}})
    assert small == "X (family 6 model 1, avx2, L2 256 KiB a core, L3 768 KiB)"
