"""Result files and in-memory results into store :class:`~.store.Record` s.

Read: ``swishbench.run/1`` and ``/2`` (each step's median device time, with the order-
statistic 95 % interval of that median where the raw samples are kept, and each column's
accuracy figures), ``swishbench.sweep/1`` (each row's per-player stage times, one column a
sweep point), ``swishbench.stress/1`` (each cell's deviation from the reference),
``swishbench.gate/2`` (each step's ratio and interval against its base) and
pytest-benchmark JSON. Any other file is skipped with the reason (:func:`scan`).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import numpy as np

from swishbench.harness.history.store import Figure, Record
from swishbench.harness.records.reader import ACCURACY_KEYS

ACCURACY_UNITS = {"vertex_rmse_mm": "mm", "vertex_max_mm": "mm", "normal_mean_deg": "deg", "normal_max_deg": "deg",
                  "reference_vertex_max_mm": "mm", "reference_normal_mean_deg": "deg"}
STRESS_FIGURES = {"positions_mm": "mm", "normals_deg": "deg", "textures_deg": "deg", "weights_rel": "ratio",
                  "select_agreement": "ratio"}
KINDS = {"swishbench.run/1": "run", "swishbench.run/2": "run", "swishbench.sweep/1": "sweep",
         "swishbench.stress/1": "stress", "swishbench.gate/2": "gate"}


class Skipped(Exception):
    """A file that is not a result the store reads (the message says why)."""


def content_sha256(data: dict) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def median_interval(samples, level: float = 0.95) -> tuple[float, float | None, float | None]:
    """The median of ``samples`` and its distribution-free interval (order statistics, from
    the binomial: scipy's ``quantile_test``); no interval under 6 samples."""
    s = np.asarray(samples, dtype=np.float64)
    med = float(np.median(s))
    if len(s) < 6:
        return med, None, None
    from scipy.stats import quantile_test

    ci = quantile_test(s, q=med, p=0.5).confidence_interval(level)
    lo, hi = float(ci.low), float(ci.high)
    return med, (lo if np.isfinite(lo) else None), (hi if np.isfinite(hi) else None)


def commit_time(commit: str | None, repo: Path | None = None) -> str | None:
    """The commit's committer date (ISO 8601) where ``repo`` (default: here) has it."""
    if not commit:
        return None
    try:
        r = subprocess.run(["git", "show", "-s", "--format=%cI", commit], cwd=repo, capture_output=True, text=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return utc(r.stdout.strip()) if r.returncode == 0 else None


def utc(when: str | None) -> str | None:
    """An ISO 8601 time in UTC (``+00:00``), so that times sort as text: a committer's local
    offset (``10:00+02:00`` is before ``09:00+00:00``) does not."""
    if not when:
        return None
    try:
        from datetime import datetime, timezone

        t = datetime.fromisoformat(when.replace("Z", "+00:00"))
    except ValueError:
        return None
    if t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    return t.astimezone(timezone.utc).isoformat(timespec="seconds")


def from_dict(data: dict, source: str | None = None, repo: Path | None = None) -> Record:
    """The record of one result document; :class:`Skipped` where it is not one the store reads."""
    if not isinstance(data, dict):
        raise Skipped("not a JSON object")
    schema = data.get("schema")
    if schema in KINDS:
        record = {"run": _run, "sweep": _sweep, "stress": _stress, "gate": _gate}[KINDS[schema]](data)
    elif "benchmarks" in data and "machine_info" in data:
        record = _pytest_benchmark(data)
    elif schema:
        raise Skipped(f"schema {schema!r} is not one the store reads ({', '.join(KINDS)}, pytest-benchmark)")
    else:
        raise Skipped("no 'schema' key, and not pytest-benchmark JSON")
    record.source, record.schema = source, schema or "pytest-benchmark"
    record.content_sha256 = content_sha256(data)
    record.commit_time = utc(record.commit_time) or commit_time(record.git_commit, repo)
    record.created = utc(record.created) or record.created
    return record


def from_file(path: Path, repo: Path | None = None) -> Record:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise Skipped(f"cannot read ({e.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise Skipped(f"not JSON ({e})") from None
    return from_dict(data, str(path), repo)


def scan(paths: list[Path], repo: Path | None = None):
    """Each JSON file under ``paths`` (files or folders, recursively): (path, Record) or (path, reason skipped)."""
    for p in paths:
        files = sorted(Path(p).rglob("*.json")) if Path(p).is_dir() else [Path(p)]
        for f in files:
            try:
                yield f, from_file(f, repo)
            except Skipped as e:
                yield f, str(e)


def _git(machine: dict) -> tuple[str | None, bool | None]:
    g = machine.get("git") or {}
    return g.get("commit"), g.get("dirty")


def _scene(data: dict) -> tuple[str | None, str | None]:
    scene = data.get("scene")
    if isinstance(scene, dict):
        spec = scene.get("spec", scene)
        return scene.get("name"), content_sha256(spec)[:16] if isinstance(spec, dict) else None
    if isinstance(scene, str):
        return Path(scene).stem, None
    return None, None


def _base(kind: str, data: dict, machine: dict) -> Record:
    commit, dirty = _git(machine)
    name, shash = _scene(data)
    arts = [[a.get("asset"), a.get("bake_sha256"), a.get("model_sha256")] for a in data.get("artifacts") or []
            if isinstance(a, dict)] or None
    return Record(kind=kind, content_sha256="", machine=machine, created=data.get("created"), git_commit=commit,
                  dirty=dirty, scene=name, scene_hash=shash, artifacts=arts)


def _accuracy_figures(column: str, acc: dict) -> list[Figure]:
    out = []
    dev = acc.get("reference_deviation") or {}
    values = {**{k: acc.get(k) for k in ACCURACY_KEYS}, "reference_vertex_max_mm": dev.get("vertex_max_mm"),
              "reference_normal_mean_deg": dev.get("normal_mean_deg")}
    cis = {"vertex_rmse_mm": acc.get("vertex_rmse_ci_mm"), "normal_mean_deg": acc.get("normal_mean_ci_deg")}
    for key, value in values.items():
        if isinstance(value, (int, float)) and np.isfinite(value):
            ci = cis.get(key) or (None, None)
            out.append(Figure(column, "accuracy", key, ACCURACY_UNITS[key], float(value), ci[0], ci[1]))
    return out


def _run(data: dict) -> Record:
    rec = _base("run", data, data.get("machine") or {})
    for b in data.get("backends") or []:
        for s in b.get("stages") or []:
            raw = (s.get("samples_us") or {}).get("device")
            if raw:
                med, lo, hi = median_interval(raw)
            else:
                med, lo, hi = float(s["median_us"]), None, None
            rec.figures.append(Figure(b["name"], s["stage"], "median_us", "us", med, lo, hi,
                                      int(s.get("players", 1)), len(raw) if raw else None))
        rec.figures += _accuracy_figures(b["name"], b.get("accuracy") or {})
    return rec


def _sweep(data: dict) -> Record:
    rec = _base("sweep", data, data.get("machine") or {})
    for row in data.get("rows") or []:
        point = ",".join(f"{k}={v}" for k, v in sorted((row.get("values") or {}).items()))
        column = f"{row.get('backend')} [{point}]" if point else str(row.get("backend"))
        players = int(row.get("players") or 1)
        for stage, fig in (row.get("stages") or {}).items():
            if isinstance(fig, dict) and isinstance(fig.get("per_player_us"), (int, float)):
                rec.figures.append(Figure(column, stage, "median_us", "us", fig["per_player_us"] * players,
                                          players=players))
        if isinstance(row.get("frame_per_player_us"), (int, float)):
            rec.figures.append(Figure(column, "frame", "median_us", "us", row["frame_per_player_us"] * players,
                                      players=players))
        rec.figures += _accuracy_figures(column, row.get("accuracy") or {})
    return rec


def _stress(data: dict) -> Record:
    rec = _base("stress", data, data.get("machine") or {})
    rec.scene = rec.scene or "stress"
    for cell in data.get("cells") or []:
        for key, unit in STRESS_FIGURES.items():
            value = cell.get(key)
            if isinstance(value, (int, float)) and np.isfinite(value):
                rec.figures.append(Figure(cell.get("target", "?"), cell.get("case", "?"), key, unit, float(value),
                                          players=cell.get("players")))
    return rec


def _gate(data: dict) -> Record:
    rec = _base("gate", data, data.get("machine") or {})
    rec.git_commit, rec.dirty = data.get("head_sha") or rec.git_commit, data.get("head_dirty", rec.dirty)
    rec.scene = Path(str(data.get("scene") or "gate")).stem
    code = data.get("exit_code")
    rec.status = "ok" if code in (0, 1) else "failed"
    rec.reason = data.get("why_not_judged") or (f"exit {code}" if rec.status == "failed" else None)
    for s in (data.get("comparison") or {}).get("steps") or []:
        if isinstance(s.get("ratio"), (int, float)) and np.isfinite(s["ratio"]):
            ci = s.get("ci") or (None, None)
            rec.figures.append(Figure(s["column"], s["step"], f"ratio_{s.get('statistic') or 'median'}", "ratio",
                                      s["ratio"], ci[0], ci[1], n=s.get("n_new")))
    return rec


def _pytest_benchmark(data: dict) -> Record:
    info = data.get("machine_info") or {}
    cpu = info.get("cpu") or {}
    machine = {"cpu": cpu.get("brand_raw"), "usable_cores": cpu.get("count")}
    if cpu.get("family") is not None and cpu.get("model") is not None:  # py-cpuinfo's identity, as machine.cpu_id's
        flags = set(cpu.get("flags") or [])
        simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd") if f in flags), None)
        machine["cpu_id"] = {"vendor": cpu.get("vendor_id_raw"), "family": cpu["family"], "model": cpu["model"],
                             "simd": simd}
    commit = data.get("commit_info") or {}
    rec = Record(kind="pytest-benchmark", content_sha256="", machine=machine, created=data.get("datetime"),
                 git_commit=commit.get("id"), dirty=commit.get("dirty"), commit_time=commit.get("time"),
                 scene=None)
    for bench in data.get("benchmarks") or []:
        extra = bench.get("extra_info") or {}
        column = extra.get("column") or bench.get("fullname") or bench.get("name")
        stats = bench.get("stats") or {}
        raw = stats.get("data")
        if raw:
            med, lo, hi = median_interval([1e6 * v for v in raw])
        elif isinstance(stats.get("median"), (int, float)):
            med, lo, hi = 1e6 * float(stats["median"]), None, None
        else:
            continue
        rec.scene = rec.scene or extra.get("scene")
        rec.figures.append(Figure(column, extra.get("stage", "call"), "median_us", "us", med, lo, hi,
                                  int(extra.get("players", 1)), len(raw) if raw else stats.get("rounds")))
    rec.scene = rec.scene or "pytest-benchmark"
    return rec
