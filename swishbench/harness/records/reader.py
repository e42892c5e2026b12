"""Result files as samples to compare: `swishbench run` JSON (``swishbench.run/1`` and
``/2``) and pytest-benchmark JSON, read into one shape.

A :class:`ResultSet` holds, per (backend column, step), the samples of the step's device
time [us] (``swishbench.run/2``: every raw sample; ``/1`` kept only medians, so its
steps hold their median alone and compare as inconclusive), the accuracy figures per
column, the machine fingerprint and the calibration workload's time (the machine's own
speed, to normalise against a baseline from another day or machine).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from swishbench.errors import SwishbenchError

RUN_SCHEMAS = ("swishbench.run/1", "swishbench.run/2")
ACCURACY_KEYS = ("vertex_rmse_mm", "vertex_max_mm", "normal_mean_deg", "normal_max_deg")


@dataclass
class ResultSet:
    source: str
    kind: str  # "run/2", "run/1", "pytest-benchmark"
    samples: dict[tuple[str, str], list[float]] = field(default_factory=dict)  # (column, step) -> us
    per_player: dict[tuple[str, str], int] = field(default_factory=dict)  # (column, step) -> players
    accuracy: dict[str, dict] = field(default_factory=dict)  # column -> figures
    machine: dict = field(default_factory=dict)
    calibration_us: float | None = None
    calibration_samples_us: list[float] = field(default_factory=list)  # the workload's samples, where recorded
    devices: dict[tuple[str, str], str] = field(default_factory=dict)  # (column, step) -> cpu, cuda, ...
    scene: str = ""
    raw: bool = True  # samples are raw samples (else medians only)
    artifacts: dict = field(default_factory=dict)  # asset -> (bake sha256, model sha256)

    def keys(self) -> list[tuple[str, str]]:
        return list(self.samples)


# What tells two CPUs apart where their names agree ("AMD EPYC" on a VM): see machine.cpu_identity.
CPU_ID_KEYS = ("vendor", "family", "model", "simd")


def fingerprint(machine: dict) -> dict:
    """What makes two machines the same for timing: CPU model (name, and where recorded its
    family, model and SIMD width), usable cores, GPU names."""
    gpus = machine.get("gpu") or []
    cpu_id = machine.get("cpu_id") or {}
    return {"cpu": machine.get("cpu"), **{f"cpu_{k}": cpu_id.get(k) for k in CPU_ID_KEYS},
            "usable_cores": machine.get("usable_cores"),
            "gpu": [g.get("name") for g in gpus] if isinstance(gpus, list) else None}


def machines_differ(a: dict, b: dict) -> dict:
    """The fingerprint keys on which two machines differ, {key: (a's, b's)}; a CPU identity
    key one of them did not record (a result from before it was recorded) is not one."""
    fa, fb = fingerprint(a), fingerprint(b)
    return {k: (fa[k], fb[k]) for k in fa
            if fa[k] != fb[k] and not (k.startswith("cpu_") and None in (fa[k], fb[k]))}


def load(path: str | Path) -> ResultSet:
    """Read a result file; a file of another kind is a clear error naming it."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise SwishbenchError(f"{path}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise SwishbenchError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    if isinstance(data, dict) and data.get("schema") in RUN_SCHEMAS:
        return _from_run(path, data)
    if isinstance(data, dict) and "benchmarks" in data and "machine_info" in data:
        return _from_pytest_benchmark(path, data)
    schema = data.get("schema") if isinstance(data, dict) else None
    raise SwishbenchError(f"{path}: not a swishbench run result ({', '.join(RUN_SCHEMAS)}) nor a pytest-benchmark "
                          f"JSON (schema {schema!r})")


def _from_run(path: Path, data: dict) -> ResultSet:
    v2 = data["schema"].endswith("/2")
    machine = data.get("machine") or {}
    out = ResultSet(str(path), "run/2" if v2 else "run/1", machine=machine,
                    calibration_us=machine.get("calibration_us"),
                    calibration_samples_us=list(machine.get("calibration_samples_us") or []),
                    scene=(data.get("scene") or {}).get("name", ""), raw=v2)
    for a in data.get("artifacts") or []:
        out.artifacts[a.get("asset")] = (a.get("bake_sha256"), a.get("model_sha256"))
    for b in data["backends"]:
        for s in b["stages"]:
            key = (b["name"], s["stage"])
            raw = (s.get("samples_us") or {}).get("device")
            out.samples[key] = list(raw) if raw else [float(s["median_us"])]
            out.per_player[key] = int(s.get("players", 1))
            out.devices[key] = _device_kind(str(s.get("device") or "numpy:cpu"))
        acc = b.get("accuracy") or {}
        out.accuracy[b["name"]] = {k: acc.get(k) for k in ACCURACY_KEYS}
        dev = acc.get("reference_deviation") or {}
        out.accuracy[b["name"]]["reference_vertex_max_mm"] = dev.get("vertex_max_mm")
        out.accuracy[b["name"]]["reference_normal_mean_deg"] = dev.get("normal_mean_deg")
    return out


def _from_pytest_benchmark(path: Path, data: dict) -> ResultSet:
    """Each benchmark is a (column, step): ``extra_info`` of swishbench's plugin names them
    (else the test name is the column and 'call' the step); samples are the rounds' times
    (``--benchmark-save-data`` / ``--benchmark-json`` keep them as ``stats.data``)."""
    machine = data.get("machine_info") or {}
    out = ResultSet(str(path), "pytest-benchmark", machine={"cpu": (machine.get("cpu") or {}).get("brand_raw"),
                                                             "usable_cores": (machine.get("cpu") or {}).get("count")})
    for bench in data["benchmarks"]:
        info = bench.get("extra_info") or {}
        column = info.get("column") or bench.get("fullname") or bench["name"]
        step = info.get("stage", "call")
        key = (column, step)
        stats = bench.get("stats") or {}
        values = stats.get("data")
        out.samples[key] = [1e6 * v for v in values] if values else [1e6 * float(stats["median"])]
        out.raw = out.raw and bool(values)
        out.per_player[key] = int(info.get("players", 1))
        if "vertex_rmse_mm" in info:
            out.accuracy[column] = {k: info.get(k) for k in ACCURACY_KEYS}
    return out


def _device_kind(where: str) -> str:
    """'cpu', or the first other device a step's 'backend:device' (or a transfer between
    two of them) names: 'numba:cpu' -> 'cpu', 'numba:cpu -> warp:cuda' -> 'cuda'."""
    parts = where.replace("->", " ").replace("+", " ").split()
    devices = [part.split(":", 1)[1] for part in parts if ":" in part]
    return next((d for d in devices if d != "cpu"), "cpu")
