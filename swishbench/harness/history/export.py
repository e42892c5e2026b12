"""Store records out to the tools CI users already run.

- **Bencher Metric Format** (https://bencher.dev/docs/reference/bencher-metric-format):
  ``{benchmark: {measure: {value, lower_value, upper_value}}}``, one document a record, for
  ``bencher run --adapter json --file``. A step's time goes to Bencher's built-in
  ``latency`` measure, in nanoseconds as that measure is, for the whole step (the players
  are in the benchmark's name); each accuracy figure is a measure of its own
  (``vertex-rmse-mm``, ...).
- **pytest-benchmark JSON**: the file ``pytest --benchmark-json`` writes (its
  ``machine_info``, ``commit_info``, ``benchmarks[].stats`` in seconds), one a record, which
  ``pytest-benchmark compare`` and ``--benchmark-compare`` read. Only the figures the store
  keeps are there: the median, and the interval as min/max (the raw rounds are not stored).
"""

from __future__ import annotations

import re

from swishbench.harness.history.store import Figure, Record


def benchmark_name(record: Record, f: Figure) -> str:
    players = f" ({f.players} players)" if f.players else ""
    return f"{record.scene or 'scene'}/{f.column}/{f.step}{players}"


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def bencher(record: Record, figures: list[Figure]) -> dict:
    """One record as a BMF document."""
    out: dict[str, dict] = {}
    for f in figures:
        if f.unit == "us" and f.metric == "median_us":
            name, measure, scale = benchmark_name(record, f), "latency", 1e3
        else:
            name, measure, scale = f"{record.scene or 'scene'}/{f.column}/{f.step}", _slug(f.metric), 1.0
        metric = {"value": f.value * scale}
        if f.lo is not None and f.hi is not None:
            metric.update(lower_value=f.lo * scale, upper_value=f.hi * scale)
        out.setdefault(name, {})[measure] = metric
    return out


def pytest_benchmark(record: Record, figures: list[Figure]) -> dict:
    """One record as a pytest-benchmark JSON document (its timing figures)."""
    machine = record.machine or {}
    cpu_id = machine.get("cpu_id") or {}
    benchmarks = []
    for f in figures:
        if f.unit != "us" or f.metric != "median_us":
            continue
        s = f.value * 1e-6
        lo = f.lo * 1e-6 if f.lo is not None else s
        hi = f.hi * 1e-6 if f.hi is not None else s
        benchmarks.append({
            "group": record.scene, "name": f"{f.column}|{f.step}", "fullname": benchmark_name(record, f),
            "params": None, "param": None,
            "extra_info": {"column": f.column, "stage": f.step, "players": f.players, "scene": record.scene,
                           "store_record": record.id},
            "options": {"disable_gc": False, "timer": "swishbench", "min_rounds": 1, "max_time": 0.0,
                        "min_time": 0.0, "warmup": False},
            "stats": {"min": lo, "max": hi, "mean": s, "stddev": 0.0, "rounds": int(f.n or 1), "median": s,
                      "iqr": 0.0, "q1": lo, "q3": hi, "iqr_outliers": 0, "stddev_outliers": 0, "outliers": "0;0",
                      "ld15iqr": lo, "hd15iqr": hi, "ops": 1.0 / s if s > 0 else 0.0, "total": s * int(f.n or 1),
                      "iterations": 1},
        })
    return {
        "machine_info": {"node": "", "processor": machine.get("cpu") or "", "machine": "", "python_compiler": "",
                         "python_implementation": "CPython", "python_version": machine.get("python") or "",
                         "release": "", "system": "",
                         "cpu": {"brand_raw": machine.get("cpu"), "count": machine.get("usable_cores"),
                                 "family": cpu_id.get("family"), "model": cpu_id.get("model"),
                                 "vendor_id_raw": cpu_id.get("vendor")}},
        "commit_info": {"id": record.git_commit, "time": record.commit_time, "dirty": bool(record.dirty),
                        "project": "swishbench", "branch": None},
        "benchmarks": benchmarks,
        "datetime": record.created or "",
        "version": "5.1.0",
    }
