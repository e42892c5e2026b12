"""`swishbench compare` and the gate's statistics: one decision rule on synthetic samples, by
process and by block, accuracy beside speed, accepted regressions, the calibration
normalisation, and the exit codes (0 judged, 1 regression, 3 could not judge, 2 bad input)."""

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


def invoke(*args):
    return CliRunner().invoke(app, ["compare", *map(str, args)])


def processes(directory, n, samples_of, rng, offset_sd=0.05, **kw):
    """``n`` run files of one commit in ``directory``, each a process with its own offset."""
    directory.mkdir()
    for i in range(n):
        off = float(np.exp(rng.normal(0.0, offset_sd)))
        run_json(directory / f"run-{i}.json", {k: off * v for k, v in samples_of(rng).items()}, **kw)
    return directory


def test_one_process_a_side_is_not_judged_without_a_stated_spread(tmp_path):
    """Two single runs of one commit: the samples inside a process do not show how far
    processes move apart (3-7 % on a quiet machine, 28 % on a busy one), so a 28 % gap
    between two such runs is not a verdict: exit 3, and why."""
    rng = np.random.default_rng(0)
    a = run_json(tmp_path / "a.json", {("numba:cpu", "frame"): 5.77 * noise(rng)})
    b = run_json(tmp_path / "b.json", {("numba:cpu", "frame"): 4.50 * noise(rng)})
    result = invoke(a, b)
    assert result.exit_code == 3, result.output
    assert "NOT JUDGED" in result.output and "one process a side" in " ".join(result.output.split())
    cmp = cmp_mod.compare(load(a), load(b))
    assert cmp.steps[0].verdict == "not judged" and cmp.exit_code() == 3 and "process" in cmp.why_not_judged()


def test_a_stated_process_spread_widens_the_interval_and_judges(tmp_path):
    rng = np.random.default_rng(1)
    base = run_json(tmp_path / "a.json", {("numba:cpu", "deform"): noise(rng)})
    new = run_json(tmp_path / "b.json", {("numba:cpu", "deform"): 1.3 * noise(rng)})
    result = invoke(base, new, "--process-spread", "0.05", "--markdown", tmp_path / "r.md")
    assert result.exit_code == 1, result.output
    assert "SLOWER" in result.output and "1 regression" in result.output
    assert "| numba:cpu | deform |" in (tmp_path / "r.md").read_text()
    assert "**FAIL" in (tmp_path / "r.md").read_text()
    faster = invoke(new, base, "--process-spread", "0.05")
    assert faster.exit_code == 0 and "faster" in faster.output
    small = run_json(tmp_path / "c.json", {("numba:cpu", "deform"): 1.08 * noise(rng)})
    within = cmp_mod.compare(load(base), load(small), threshold=0.05, process_spread=0.10)
    assert within.steps[0].verdict == "undecided" and within.exit_code() == 3  # inside the spread: no exit 1


def test_several_processes_a_side_are_judged_by_process(tmp_path):
    """A directory of run files a side (e.g. a gate's --keep): the unit is the process."""
    rng = np.random.default_rng(2)
    same = lambda r: {("numba:cpu", "deform"): noise(r), ("numba:cpu", "select"): noise(r, scale=10.0)}  # noqa: E731
    a = processes(tmp_path / "a", 6, same, rng)
    b = processes(tmp_path / "b", 6, same, rng)
    ok = invoke(a, b)
    assert ok.exit_code == 0, ok.output
    slow = lambda r: {("numba:cpu", "deform"): 1.4 * noise(r), ("numba:cpu", "select"): noise(r, scale=10.0)}  # noqa: E731
    c = processes(tmp_path / "c", 6, slow, rng)
    bad = cmp_mod.compare([load(p) for p in sorted(a.glob("*.json"))], [load(p) for p in sorted(c.glob("*.json"))])
    verdicts = {s.step: s.verdict for s in bad.steps}
    assert verdicts["deform"] == "slower" and verdicts["select"] != "slower" and bad.exit_code() == 1
    assert all(s.statistic == "process medians" for s in bad.steps)
    two = cmp_mod.compare([load(p) for p in sorted(a.glob("*.json"))[:2]], [load(p) for p in sorted(c.glob("*.json"))[:2]])
    assert two.steps[0].verdict == "not judged" and "too few processes" in two.steps[0].why


def test_heavy_tailed_noise_without_a_shift_is_not_slower(tmp_path):
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        a = load(run_json(tmp_path / "a.json", {("c", "s"): noise(rng, kind="heavy")}))
        b = load(run_json(tmp_path / "b.json", {("c", "s"): noise(rng, kind="heavy")}))
        assert cmp_mod.compare(a, b, process_spread=0.05).steps[0].verdict != "slower"


def test_too_few_samples_and_medians_only_are_not_judged(tmp_path):
    a = load(run_json(tmp_path / "a.json", {("c", "s"): [100.0, 101.0, 99.0]}))
    b = load(run_json(tmp_path / "b.json", {("c", "s"): [150.0, 151.0, 149.0]}))
    cmp = cmp_mod.compare(a, b, process_spread=0.05)
    assert cmp.steps[0].verdict == "not judged" and "too few samples" in cmp.steps[0].why and cmp.exit_code() == 3
    v1 = load(run_json(tmp_path / "v1.json", {("c", "s"): [100.0]}, schema="swishbench.run/1"))
    cmp = cmp_mod.compare(v1, a)
    assert cmp.steps[0].verdict == "not judged" and any("medians only" in w for w in cmp.warnings)


def test_a_step_in_one_result_only_is_named_and_not_a_pass(tmp_path):
    rng = np.random.default_rng(3)
    a = run_json(tmp_path / "a.json", {("numba:cpu", "deform"): noise(rng), ("numba:cpu", "unpack"): noise(rng)})
    b = run_json(tmp_path / "b.json", {("numba:cpu", "deform"): noise(rng), ("numba:cpu", "unpack2"): noise(rng)})
    result = invoke(a, b, "--process-spread", "0.05")
    assert result.exit_code == 3, result.output
    cmp = cmp_mod.compare(load(a), load(b), process_spread=0.05)
    only = {s.step: s.why for s in cmp.steps if s.verdict == "not judged"}
    assert "only the base" in only["unpack"] and "only the new" in only["unpack2"]
    none = cmp_mod.compare(load(a), load(b), steps=["frame"])
    assert none.exit_code() == 3 and "no (column, step)" in none.why_not_judged()


def test_accuracy_is_gated_beside_speed_and_accepted_entries_pass(tmp_path):
    rng = np.random.default_rng(2)
    s = {("numba:cpu", "deform"): noise(rng)}
    base = run_json(tmp_path / "a.json", s)
    worse = run_json(tmp_path / "b.json", s, accuracy={"numba:cpu": {"vertex_rmse_mm": 1.5, "normal_mean_deg": 1.0}})
    result = invoke(base, worse, "--process-spread", "0.05")
    assert result.exit_code == 1 and "vertex_rmse_mm" in result.output  # a planted 0.5 mm loss is caught
    accepted = tmp_path / "accepted.toml"
    accepted.write_text('[[accepted]]\nbackend = "numba:cpu"\nstage = "vertex_rmse_mm"\nmax_delta = 0.6\n'
                        'what = "smaller basis"\nwhy = "memory budget"\n')
    ok = invoke(base, worse, "--accepted", accepted, "--process-spread", "0.05")
    assert ok.exit_code == 0 and "accepted" in ok.output


def test_normalising_carries_the_calibrations_interval_and_refuses_gpu_steps(tmp_path):
    rng = np.random.default_rng(3)
    values = noise(rng)
    cal = list(1000.0 * (1 + 0.01 * rng.standard_normal(15)))
    base = load(run_json(tmp_path / "a.json", {("c", "s"): values}, machine=dict(MACHINE, calibration_samples_us=cal)))
    slow_machine = dict(MACHINE, cpu="Slower CPU", calibration_us=1500.0,
                        calibration_samples_us=[1.5 * v for v in cal[::-1]])
    new = load(run_json(tmp_path / "b.json", {("c", "s"): 1.5 * values}, machine=slow_machine))
    raw = cmp_mod.compare(base, new, process_spread=0.02)
    assert raw.steps[0].verdict == "slower" and any("machines differ" in w for w in raw.warnings)
    norm = cmp_mod.compare(base, new, normalize=True, process_spread=0.02)
    assert norm.steps[0].verdict == "unchanged" and norm.normalized_by == pytest.approx(1.5, rel=0.01)
    wide, tight = norm.steps[0].ci, cmp_mod.compare(base, base, process_spread=0.02).steps[0].ci
    assert wide[1] - wide[0] > tight[1] - tight[0]  # the calibration's own spread is in the interval
    old = load(run_json(tmp_path / "c.json", {("c", "s"): values}))  # a median only: no spread to carry
    assert cmp_mod.compare(old, new, normalize=True, process_spread=0.02).exit_code() == 3
    gpu = tmp_path / "g.json"
    data = json.loads(run_json(gpu, {("torch", "s"): values}, machine=slow_machine).read_text())
    data["backends"][0]["stages"][0]["device"] = "torch:cuda"
    gpu.write_text(json.dumps(data))
    g = cmp_mod.compare(load(gpu), load(gpu), normalize=True, process_spread=0.02)
    assert g.steps[0].verdict == "not judged" and "GPU" in g.steps[0].why


def test_bad_input_is_a_clear_error_with_exit_2(tmp_path):
    rng = np.random.default_rng(4)
    good = run_json(tmp_path / "a.json", {("c", "s"): noise(rng)})
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "swishbench.sweep/1"}))
    (tmp_path / "empty").mkdir()
    for args, text in (([str(good), str(other)], "not a swishbench run result"),
                       ([str(good), str(tmp_path / "missing.json")], "cannot read"),
                       ([str(good), str(run_json(tmp_path / "b.json", {("c", "s"): noise(rng)}, scene="t"))],
                        "different scenes"),
                       ([str(good), str(tmp_path / "empty")], "no .json result"),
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
    assert cmp_mod.compare(r, r, process_spread=0.05).steps[0].verdict == "unchanged"


def test_a_process_offset_is_not_a_regression_when_pairs_come_in_blocks():
    """Each block (one pair of worker processes) carries its own offset for its life: taken
    pair by pair, 16 blocks x 5 pairs with one slow head process read as slower; taken by
    block, the interval is wide and the verdict is not "slower"."""
    rng = np.random.default_rng(3)
    blocks = np.repeat(np.arange(16), 5)
    offset = np.exp(rng.normal(0.0, 0.05, 16))[blocks]  # per-process luck, no change in the code
    offset[blocks == 0] *= 1.5  # one unlucky head process
    base = rng.lognormal(np.log(100.0), 0.03, 80)
    new = 1.04 * base * offset * rng.lognormal(0.0, 0.03, 80)
    by_pair = cmp_mod.block_interval(base, new, None, 0.99)
    by_block = cmp_mod.block_interval(base, new, blocks, 0.99)
    assert by_block[1][1] - by_block[1][0] > by_pair[1][1] - by_pair[1][0]
    assert cmp_mod.interval_verdict(by_block[1], 0.05)[0] != "slower"


def paired(n_blocks, head_factor, rng, per_block=5, offset_sd=0.02):
    blocks = np.repeat(np.arange(n_blocks), per_block)
    off = np.exp(rng.normal(0.0, offset_sd, n_blocks))[blocks]
    base = rng.lognormal(np.log(100.0), 0.02, len(blocks))
    return base, head_factor * base * off * rng.lognormal(0.0, 0.02, len(blocks)), blocks


def test_the_stopping_rule_and_the_verdict_are_one_test():
    """A slowdown whose interval clears 1 + t is 'slower' (exit 1) whatever a rank test says:
    the case that stopped as decided and then exited 0 as inconclusive is a regression now."""
    rng = np.random.default_rng(7)
    base, new, blocks = paired(16, 1.095, rng)
    cmp = cmp_mod.compare_paired({("numba:cpu", "deform", "p25"): base}, {("numba:cpu", "deform", "p25"): new},
                                 threshold=0.05, alpha=0.05, blocks=blocks, min_blocks=16)
    (row,) = cmp.steps
    assert row.ci[0] > 1.05 and row.verdict == "slower" and cmp.decided and cmp.exit_code() == 1
    base, new, blocks = paired(16, 1.05, rng)  # a slowdown of the threshold itself: no number of blocks decides
    straddle = cmp_mod.compare_paired({("c", "s", "p25"): base}, {("c", "s", "p25"): new},
                                      threshold=0.05, blocks=blocks, min_blocks=16)
    assert straddle.steps[0].verdict == "undecided" and not straddle.decided and straddle.exit_code() == 3


def test_the_familywise_level_counts_every_step_statistic_and_look():
    rng = np.random.default_rng(8)
    base, new, blocks = paired(16, 1.0, rng)
    keys = [("numba:cpu", s, st) for s in ("inference", "deform", "select") for st in ("p25", "mean")]
    cmp = cmp_mod.compare_paired({k: base for k in keys}, {k: new for k in keys}, alpha=0.05, blocks=blocks,
                                 min_blocks=16, looks=4)
    assert cmp.tests == 24 and all(s.confidence == pytest.approx(1 - 0.05 / 24) for s in cmp.steps)
    one = cmp_mod.compare_paired({keys[0]: base}, {keys[0]: new}, alpha=0.05, blocks=blocks, min_blocks=16)
    assert (cmp.steps[0].ci[1] - cmp.steps[0].ci[0]) > (one.steps[0].ci[1] - one.steps[0].ci[0])


def test_a_slowdown_of_one_call_in_five_is_seen_by_the_rounds_trimmed_mean():
    """One deform call in five at 1.6x: a round's p25 barely moves, its mean of the samples
    at or below their p95 (the gate worker's tmean) rises ~9.5 %."""
    from swishbench.harness.gate_worker import trimmed_mean_us

    rng = np.random.default_rng(9)
    n_blocks, per_block, calls = 16, 5, 40
    figures = {"base": {"p25": [], "tmean": []}, "head": {"p25": [], "tmean": []}}
    for _ in range(n_blocks * per_block):
        for side in ("base", "head"):
            t = 100.0 * rng.lognormal(0.0, 0.02, calls)
            if side == "head":
                t[rng.random(calls) < 0.2] *= 1.6
            figures[side]["p25"].append(np.quantile(t, 0.25))
            figures[side]["tmean"].append(trimmed_mean_us(1e-6 * t))
    blocks = np.repeat(np.arange(n_blocks), per_block)
    series = {side: {("numba:cpu", "deform", st): v for st, v in f.items()} for side, f in figures.items()}
    cmp = cmp_mod.compare_paired(series["base"], series["head"], threshold=0.05, blocks=blocks, min_blocks=16)
    verdicts = {s.statistic: s.verdict for s in cmp.steps}
    assert verdicts["tmean"] == "slower" and verdicts["p25"] != "slower" and cmp.exit_code() == 1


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
