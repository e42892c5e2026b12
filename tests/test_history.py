"""The results store, its imports, step detection, exports and the backfill's mechanics."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from swishbench.harness.history import export, ingest, steps
from swishbench.harness.history.series import load_series
from swishbench.harness.history.store import Store, machine_key

ZEN5 = {"cpu": "AMD EPYC", "cpu_id": {"vendor": "AuthenticAMD", "family": 26, "model": 2, "simd": "avx512f"},
        "usable_cores": 2}
EPYC = {"cpu": "AMD EPYC", "cpu_id": {"vendor": "AuthenticAMD", "family": 25, "model": 1, "simd": "avx2"},
        "usable_cores": 2}


def run_doc(commit: str, machine: dict, deform_us: float, rng, players: int = 19, scene: str = "gate") -> dict:
    """A swishbench.run/2 document of the shape `swishbench run --json` writes."""
    samples = list(deform_us * np.exp(rng.normal(0, 0.01, 40)))
    return {"schema": "swishbench.run/2", "created": "2026-12-24T10:00:00+00:00",
            "machine": {**machine, "git": {"commit": commit, "dirty": False}},
            "scene": {"name": scene, "spec": {"scene": {"name": scene}, "players": [{"count": players}]}},
            "artifacts": [{"asset": "default_body", "bake_sha256": "b" * 64, "model_sha256": "m" * 64}],
            "backends": [{"name": "numba:cpu", "stages": [
                {"stage": "deform", "players": players, "median_us": float(np.median(samples)),
                 "samples_us": {"device": samples}},
                {"stage": "inference", "players": 22, "median_us": 8.0, "samples_us": {"device": [8.0] * 3}}],
                "accuracy": {"vertex_rmse_mm": 3.85, "vertex_rmse_ci_mm": [3.6, 4.1], "normal_mean_deg": 1.7}}]}


def test_a_record_is_appended_once_and_keyed_by_commit_machine_and_scene(tmp_path):
    rng = np.random.default_rng(0)
    doc = run_doc("a" * 40, ZEN5, 30.0, rng)
    with Store(tmp_path / "s.sqlite") as store:
        first = store.add(ingest.from_dict(doc, "one.json"))
        again = store.add(ingest.from_dict(json.loads(json.dumps(doc)), "copy.json"))
        other = store.add(ingest.from_dict(run_doc("a" * 40, ZEN5, 30.0, rng), "rerun.json"))
        assert first and again is None and other and other != first  # the same content once; a rerun is a record
        (r, *_) = store.records()
        assert (r.git_commit, r.dirty, r.scene, r.kind) == ("a" * 40, False, "gate", "run")
        assert r.machine_key == "AMD EPYC family 26 model 2 avx512f / 2 cores"
        figs = {(f.step, f.metric): f for f in store.figures([r.id])[r.id]}
    deform = figs[("deform", "median_us")]
    assert deform.lo < deform.value < deform.hi and deform.players == 19 and deform.n == 40
    assert figs[("inference", "median_us")].lo is None  # 3 samples: no interval claimed
    assert figs[("accuracy", "vertex_rmse_mm")].value == 3.85 and figs[("accuracy", "vertex_rmse_mm")].lo == 3.6


def test_machines_without_cpu_id_are_never_joined_with_identified_ones(tmp_path):
    rng = np.random.default_rng(1)
    bare = {"cpu": "AMD EPYC", "usable_cores": 2}
    assert machine_key(bare)[1] is False and machine_key(ZEN5)[1] is True
    assert machine_key(ZEN5)[0] != machine_key(EPYC)[0]  # one name, two CPUs
    with Store(tmp_path / "s.sqlite") as store:
        for i, m in enumerate((ZEN5, EPYC, bare, ZEN5)):
            store.add(ingest.from_dict(run_doc(f"{i:040d}", m, 30.0 + i, rng)))
        series, _ = load_series(store, step="deform")
    by_machine = {s.machine: len(s.points) for s in series}
    assert by_machine == {machine_key(ZEN5)[0]: 2, machine_key(EPYC)[0]: 1, machine_key(bare)[0]: 1}


def test_every_result_file_kind_imports_and_other_files_are_skipped_with_a_reason(tmp_path):
    rng = np.random.default_rng(2)
    (tmp_path / "run.json").write_text(json.dumps(run_doc("c" * 40, ZEN5, 30.0, rng)))
    (tmp_path / "sweep.json").write_text(json.dumps({
        "schema": "swishbench.sweep/1", "machine": ZEN5, "scene": {"name": "tradeoff", "spec": {}},
        "rows": [{"backend": "numba:cpu", "values": {"components": 8}, "players": 22, "frame_per_player_us": 5.0,
                  "stages": {"deform": {"per_player_us": 3.0}}, "accuracy": {"vertex_rmse_mm": 4.0}}]}))
    (tmp_path / "stress.json").write_text(json.dumps({
        "schema": "swishbench.stress/1", "machine": ZEN5,
        "cells": [{"case": "limits", "target": "numba:cpu:float32", "players": 256, "positions_mm": 0.2}]}))
    (tmp_path / "pb.json").write_text(json.dumps({
        "machine_info": {"cpu": {"brand_raw": "AMD EPYC", "count": 2, "family": 26, "model": 2,
                                 "vendor_id_raw": "AuthenticAMD", "flags": ["avx512f"]}},
        "commit_info": {"id": "d" * 40, "dirty": False, "time": "2026-12-24T09:00:00+00:00"},
        "benchmarks": [{"name": "t", "fullname": "t", "extra_info": {"column": "numba:cpu", "stage": "deform",
                                                                   "players": 3, "scene": "bench"},
                        "stats": {"median": 1e-5, "data": [1e-5, 1.1e-5, 0.9e-5, 1e-5, 1e-5, 1.2e-5]}}]}))
    (tmp_path / "other.json").write_text(json.dumps({"schema": "swishbench.settle_flags/1"}))
    (tmp_path / "broken.json").write_text("{not json")
    got = {p.name: r for p, r in ingest.scan([tmp_path])}
    assert {k: v.kind for k, v in got.items() if not isinstance(v, str)} == {
        "run.json": "run", "sweep.json": "sweep", "stress.json": "stress", "pb.json": "pytest-benchmark"}
    assert "settle_flags/1" in got["other.json"] and "not JSON" in got["broken.json"]
    sweep_fig = {(f.column, f.step): f for f in got["sweep.json"].figures}
    assert sweep_fig[("numba:cpu [components=8]", "deform")].value == pytest.approx(66.0)
    assert got["pb.json"].machine_key == machine_key(ZEN5)[0]  # py-cpuinfo's identity joins swishbench's


def _series(values_by_commit):
    return [f"{i:040x}" for i in range(len(values_by_commit))], values_by_commit


def test_a_planted_step_is_found_at_its_commit_with_its_size_and_an_a_a_series_has_none():
    rng = np.random.default_rng(3)
    hits = quiet = 0
    for _ in range(20):
        v = np.exp(rng.normal(0, 0.02, 20)) * 30
        v[10:] *= 1.15
        found = steps.detect(*_series([[x] for x in v]))
        hits += len(found) == 1 and found[0].index == 10 and found[0].lo < 1.15 < found[0].hi
        quiet += not steps.detect(*_series([[x] for x in np.exp(rng.normal(0, 0.02, 20)) * 30]))
    assert hits >= 18 and quiet >= 19


def test_a_step_inside_the_noise_is_not_reported():
    rng = np.random.default_rng(4)
    v = np.exp(rng.normal(0, 0.05, 20)) * 30
    v[10:] *= 1.01  # 1 % under 5 % noise: nothing to claim
    assert steps.detect(*_series([[x] for x in v])) == []


def test_a_machine_episode_cancels_in_the_common_factor_and_a_kernels_step_stays(tmp_path):
    """Every stage 1.6x slower in the first four runs (a machine's slow episode), deform (and
    the frame containing it) 15 % slower from commit 10: searched relative to the run's common
    factor, deform steps once, at 10, by ~1.15; the factor's own series steps at 4, by ~1/1.6;
    searched on the figures themselves, the episode shows as a step in every stage."""
    from swishbench.harness.history.series import COMMON_STEP, common_factor

    rng = np.random.default_rng(8)
    stages = ("inference", "deform", "select", "unpack", "frame")
    with Store(tmp_path / "s.sqlite") as store:
        for i in range(20):
            doc = run_doc(f"{i:040x}", ZEN5, 30.0, rng)
            doc["backends"][0]["stages"] = [
                {"stage": st, "players": 19, "median_us": 30.0 * (1.6 if i < 4 else 1.0)
                 * (1.15 if i >= 10 and st in ("deform", "frame") else 1.0) * float(np.exp(rng.normal(0, 0.01)))}
                for st in stages]
            rec = ingest.from_dict(doc, repo=Path("/"))
            rec.commit_time = f"2026-12-{1 + i:02d}T00:00:00+00:00"
            store.add(rec)
        series, _ = load_series(store, metric="median_us")
    relative, factors = common_factor(series)
    assert len(factors) == 1 and factors[0].step == COMMON_STEP and len(factors[0].points) == 20
    found = {s.step: steps.detect(*r.by_commit()) for s, r in zip(series, relative)}
    assert [f.index for f in found["deform"]] == [10] and 1.10 < found["deform"][0].ratio < 1.20
    assert [f.index for f in found["frame"]] == [10]
    assert not found["inference"] and not found["select"] and not found["unpack"]
    (common,) = [steps.detect(*f.by_commit()) for f in factors]
    assert [f.index for f in common] == [4] and abs(common[0].ratio - 1 / 1.6) < 0.05
    absolute = {s.step: steps.detect(*s.by_commit()) for s in series}
    assert all(4 in [f.index for f in absolute[st]] for st in stages)
    # too few series to tell a machine from a kernel: unchanged, no factor
    few, none = common_factor(series[:2])
    assert few == series[:2] and none == []


def test_bencher_export_validates_against_the_published_bmf_schema_and_pytest_benchmark_loads_its_export(tmp_path):
    import jsonschema

    # https://bencher.dev/docs/reference/bencher-metric-format ("Bencher Metric Format (BMF) JSON Schema")
    bmf_schema = {"$id": "https://bencher.dev/bmf.json", "$schema": "http://json-schema.org/draft-07/schema",
                  "type": "object", "patternProperties": {".+": {"type": "object", "patternProperties": {".+": {
                      "type": "object", "properties": {"value": {"type": "number"}, "lower_value": {"type": "number"},
                                                       "upper_value": {"type": "number"}},
                      "required": ["value"]}}}}}
    rng = np.random.default_rng(5)
    with Store(tmp_path / "s.sqlite") as store:
        store.add(ingest.from_dict(run_doc("e" * 40, ZEN5, 30.0, rng)))
        (r,) = store.records()
        figs = store.figures([r.id])[r.id]
    bmf = export.bencher(r, figs)
    jsonschema.validate(bmf, bmf_schema)
    deform = bmf["gate/numba:cpu/deform (19 players)"]["latency"]
    assert deform["lower_value"] < deform["value"] < deform["upper_value"]
    assert deform["value"] == pytest.approx(1e3 * next(f.value for f in figs if f.step == "deform"))  # ns
    assert bmf["gate/numba:cpu/accuracy"]["vertex-rmse-mm"]["value"] == 3.85
    doc = export.pytest_benchmark(r, figs)
    for name in ("0001_base.json", "0002_head.json"):
        (tmp_path / name).write_text(json.dumps(doc))
    cli = "import sys; from pytest_benchmark.cli import main; sys.argv[0] = 'pytest-benchmark'; main()"
    done = subprocess.run([sys.executable, "-c", cli, "compare", str(tmp_path / "0001_base.json"),
                           str(tmp_path / "0002_head.json")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "numba:cpu|deform" in done.stdout  # its table lists the exported benchmark


FAKE_MAIN = '''# commit {i}
import json, sys
from pathlib import Path
args = sys.argv[1:]
if "{fail}" == "yes":
    sys.exit("this commit's harness cannot read the scene")
out = Path(args[args.index("--json") + 1])
out.write_text(json.dumps({{"schema": "swishbench.run/2", "machine": {{"cpu": "fake", "usable_cores": 2}},
    "scene": {{"name": "tiny", "spec": {{}}}}, "backends": [{{"name": "fake:cpu", "stages": [
    {{"stage": "deform", "players": 1, "median_us": {us}, "samples_us": {{"device": [{us}] * 8}}}}]}}]}}))
'''


def _fake_repo(path: Path, commits: list[tuple[float, bool]]) -> list[str]:
    """A git repository whose `python -m swishbench run` is a stub: each commit's stage time, or a failure."""
    def git(*a):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *a], cwd=path, check=True,
                              capture_output=True, text=True).stdout.strip()

    (path / "swishbench").mkdir(parents=True)
    (path / "swishbench" / "__init__.py").write_text("")  # a regular package: it wins over the installed one
    git("init", "-q")
    shas = []
    for i, (us, fail) in enumerate(commits):
        (path / "swishbench" / "__main__.py").write_text(textwrap.dedent(FAKE_MAIN.format(i=i, us=us,
                                                                                fail="yes" if fail else "no")))
        git("add", "-A")
        git("commit", "-q", "-m", f"commit {i}")
        shas.append(git("rev-parse", "HEAD"))
    return shas


def test_backfill_measures_each_commit_records_failures_with_their_reason_and_resumes(tmp_path, monkeypatch):
    from swishbench.harness.history import backfill as bf

    monkeypatch.setenv("SWISHBENCH_GATE_PIN", "0")
    repo = tmp_path / "repo"
    shas = _fake_repo(repo, [(10.0, False), (10.0, True), (12.0, False), (12.0, False)])
    store = Store(tmp_path / "s.sqlite")
    commits = bf.commits_of(repo, f"{shas[0]}~0..{shas[-1]}")
    assert commits == shas[1:]  # A..B: after A, up to B, oldest first
    summary = bf.backfill(repo, "tiny.toml", shas[:2], store, tmp_path / "arts")
    assert (summary["measured"], summary["failed"]) == (1, 1)
    failed = [r for r in store.records() if r.status == "failed"]
    assert failed[0].git_commit == shas[1] and "cannot read the scene" in failed[0].reason
    again = bf.backfill(repo, "tiny.toml", shas, store, tmp_path / "arts")
    assert (again["skipped"], again["measured"], again["failed"]) == (2, 2, 0)  # resumed: only the new ones
    series, failed = load_series(store, step="deform")
    (s,) = series
    assert [p.commit for p in s.points] == [shas[0], shas[2], shas[3]]  # commit order, the failed one beside
    assert s.machine.startswith("unidentified") is False  # this machine's identity, beside the stub's record
    budget = bf.backfill(repo, "tiny.toml", shas, store, tmp_path / "arts", repeat=3, time_budget_s=0.0)
    assert budget["measured"] == 1 and budget["left"] == 5  # the budget stops it after one commit's time is known
    store.close()


def test_record_and_history_show_from_the_command_line(tmp_path):
    rng = np.random.default_rng(6)
    for i in range(8):
        (tmp_path / "in").mkdir(exist_ok=True)
        (tmp_path / "in" / f"{i}.json").write_text(json.dumps(run_doc(f"{i:040d}", ZEN5, 30.0 * (1.2 if i >= 4 else 1),
                                                                      rng)))
    cli = [sys.executable, "-m", "swishbench"]
    r = subprocess.run(cli + ["record", str(tmp_path / "in"), "--store", str(tmp_path / "s.sqlite")],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "8 recorded" in r.stderr.replace("\n", " ")
    r = subprocess.run(cli + ["history", "show", str(tmp_path / "s.sqlite"), "--stage", "deform", "--json",
                              str(tmp_path / "show.json")], capture_output=True, text=True, env={
                                  **__import__("os").environ, "COLUMNS": "160"})
    assert r.returncode == 0, r.stderr
    (shown,) = json.loads((tmp_path / "show.json").read_text())
    assert [s["commit"] for s in shown["steps"]] == [f"{4:040d}"]
    assert "1 step(s)" in r.stdout
    missing = subprocess.run(cli + ["history", "show", str(tmp_path / "none.sqlite")], capture_output=True, text=True)
    assert missing.returncode == 2 and "no results store" in " ".join(missing.stderr.split())


def test_every_result_file_of_record_imports(tmp_path):
    root = Path(__file__).resolve().parents[1] / "results"
    kinds = set(ingest.KINDS)
    seen = 0
    for path, got in ingest.scan([root]):
        data = json.loads(path.read_text())
        if isinstance(data, dict) and (data.get("schema") in kinds or "benchmarks" in data):
            assert not isinstance(got, str), f"{path}: {got}"
            assert got.figures, f"{path}: no figures read"
            seen += 1
    assert seen >= 30  # results/ holds the project's run, sweep, stress and gate records


def test_history_show_answers_from_the_searches_kept_in_the_store_and_searches_again_what_changed(tmp_path):
    """`swishbench record` searches what it recorded; a fresh `history show` then reads the
    kept searches without importing the change-point library; a new record changes its
    series' digest, and that series is searched again (its new step found)."""
    rng = np.random.default_rng(9)
    (tmp_path / "in").mkdir()
    for i in range(8):
        (tmp_path / "in" / f"{i}.json").write_text(json.dumps(run_doc(f"{i:040d}", ZEN5, 30.0, rng)))
    cli = [sys.executable, "-m", "swishbench"]
    store = tmp_path / "s.sqlite"
    subprocess.run(cli + ["record", str(tmp_path / "in"), "--store", str(store)], check=True, capture_output=True)
    show = textwrap.dedent(f"""
        import sys
        from swishbench.cli import main
        sys.argv = ["swishbench", "history", "show", {str(store)!r}, "--json", sys.argv[1]]
        try:
            main()
        except SystemExit as e:
            assert not e.code, e.code
        print("ruptures" in sys.modules)
    """)
    r = subprocess.run([sys.executable, "-c", show, str(tmp_path / "a.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "False", "history show searched again what the store kept"
    assert not any(s["steps"] for s in json.loads((tmp_path / "a.json").read_text()))
    with Store(store) as s:  # a record added through the API (no search): its series changes
        for i in range(8, 16):
            s.add(ingest.from_dict(run_doc(f"{i:040d}", ZEN5, 36.0, rng), repo=Path("/")))
    r = subprocess.run([sys.executable, "-c", show, str(tmp_path / "b.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "True"
    deform = [s for s in json.loads((tmp_path / "b.json").read_text()) if s["step"] == "deform"]
    assert [st["commit"] for st in deform[0]["steps"]] == [f"{8:040d}"]


def test_the_common_factor_leaves_out_the_frame_and_records_it_cannot_tell_and_keeps_the_store_order():
    """The frame (containing the others) is divided by the factor but not part of it; a record
    in too few of the run's series has no factor and is left out of the relative series; the
    factor's points follow the store's order where commit times tie."""
    from swishbench.harness.history.series import Point, Series, common_factor

    def series(step, values, ids):
        s = Series("run", "m", "gate", "h", "numba:cpu", step, "median_us", "us")
        # one commit time for all: only the store's order tells the records apart
        s.points = [Point(i, f"{i:040x}", False, "2026-12-24T00:00:00+00:00", v, None, None, 19, order)
                    for order, (i, v) in enumerate(zip(ids, values))]
        return s

    ids = [9, 3, 7, 1]  # record ids out of the store's order
    parts = [series(st, [10.0, 10.0, 20.0, 10.0], ids) for st in ("inference", "deform", "select")]
    frame = series("frame", [1e3, 5e3, 1e3, 1e3], ids)  # its odd second record must not move the factor
    lonely = series("unpack", [4.0], [42])  # record 42 is in one series only
    lonely.points[0].order = 4
    relative, (factor,) = common_factor([*parts, frame, lonely])
    assert [p.record_id for p in factor.points] == [9, 3, 7, 1]
    assert [round(p.value, 6) for p in factor.points] == [1.0, 1.0, 2.0, 1.0]
    assert np.allclose([p.value for p in relative[0].points], [10.0, 10.0, 10.0, 10.0])
    assert np.allclose([p.value for p in relative[3].points], [1e3, 5e3, 500.0, 1e3])
    assert relative[4].points == []
