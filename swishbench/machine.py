"""A description of the machine a figure was measured on (every figure states it)."""

from __future__ import annotations

import functools
import os
import platform


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> dict | None:
    """The first CPU's fields of /proc/cpuinfo (read once a process), or None without it."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first CPU's block
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        return None
    return fields


def cpu_model() -> str:
    return (_cpuinfo() or {}).get("model name") or platform.processor() or platform.machine()


SIMD_FLAGS = ("avx512f", "avx2", "avx", "sse4_2", "asimd")  # widest first (/proc/cpuinfo flags)


def cpu_identity() -> dict | None:
    """What ``cpu_model`` leaves out where a VM names its CPU only by brand ("AMD EPYC" was
    a Zen 3 with AVX2 one day and a Zen 5 with AVX-512 another, 1.4-2.2x apart): vendor,
    family, model and stepping, the widest SIMD extension, and CPU 0's caches (KiB, one
    instance of each level: L2 a core, L3 the slice CPU 0 shares, e.g. one CCX on Zen).
    None where /proc/cpuinfo is not there (not Linux)."""
    fields = _cpuinfo()
    if fields is None:
        return None
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    out = {"vendor": fields.get("vendor_id") or fields.get("CPU implementer"),
           "family": _int(fields.get("cpu family")), "model": _int(fields.get("model") or fields.get("CPU part")),
           "stepping": _int(fields.get("stepping")), "simd": next((f for f in SIMD_FLAGS if f in flags), None)}
    out.update(_caches())
    return out


def _int(text):
    for base in (10, 0):  # decimal on x86; 0x... for an ARM part number
        try:
            return int(text, base)
        except (TypeError, ValueError):
            pass
    return None


def cpu_label(machine: dict) -> str:
    """The CPU as a report names it: its name and, where recorded, what tells it apart."""
    ident = machine.get("cpu_id") or {}
    parts = [f"family {ident['family']} model {ident['model']}" if ident.get("family") is not None else None,
             ident.get("simd"),
             f"L2 {ident['l2_kib']} KiB a core" if ident.get("l2_kib") else None,
             (f"L3 {ident['l3_kib'] // 1024} MiB" if ident["l3_kib"] >= 1024 else f"L3 {ident['l3_kib']} KiB")
             if ident.get("l3_kib") else None]
    parts = [p for p in parts if p]
    return f"{machine.get('cpu')}" + (f" ({', '.join(parts)})" if parts else "")


def _caches() -> dict:
    """{"l1d_kib", "l2_kib", "l3_kib"} of CPU 0 from sysfs (the keys it has)."""
    from pathlib import Path

    out = {}
    for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            level, kind = (index / "level").read_text().strip(), (index / "type").read_text().strip()
            size = (index / "size").read_text().strip()
        except OSError:
            continue
        if kind in ("Data", "Unified") and size.endswith("K") and size[:-1].isdigit():
            out[f"l{level}{'d' if level == '1' else ''}_kib"] = int(size[:-1])
    return out


GPU_FIELDS = {"name": "name", "driver_version": "driver", "memory.total": "memory"}
# The card's state when a figure was measured; asked for apart, since a driver that does
# not know one field refuses the whole query.
GPU_STATE_FIELDS = {"clocks.sm": "sm_clock", "clocks.max.sm": "sm_clock_max", "clocks.mem": "memory_clock",
                    "power.draw": "power_draw", "power.limit": "power_limit", "pstate": "pstate",
                    "temperature.gpu": "temperature_c", "clocks_event_reasons.active": "clock_event_reasons"}


def _smi(fields: dict) -> list[dict] | None:
    import shutil
    import subprocess

    if not shutil.which("nvidia-smi"):
        return None
    try:
        out = subprocess.run(["nvidia-smi", f"--query-gpu={','.join(fields)}", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    rows = [[c.strip() for c in line.split(",")] for line in out.stdout.splitlines() if line.strip()]
    return [dict(zip(fields.values(), r)) for r in rows if len(r) == len(fields)] or None


def gpu_info() -> list[dict] | None:
    """The machine's NVIDIA GPUs from nvidia-smi (name, driver, memory; and, where the driver
    reports them, SM and memory clocks, power draw and limit, P-state, temperature and the
    active clock-event (throttle) reasons), or None without one."""
    base = _smi(GPU_FIELDS)
    if base is None:
        return None
    state = _smi(GPU_STATE_FIELDS) or _smi({k: v for k, v in GPU_STATE_FIELDS.items()
                                           if not k.startswith("clocks_event")}) or []
    for gpu, extra in zip(base, state):
        gpu.update(extra)
    return base


def git_commit(path: str | os.PathLike | None = None) -> dict | None:
    """The git commit of the swishbench source tree and whether it had uncommitted changes."""
    import subprocess
    from pathlib import Path

    where = Path(path) if path else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head.stdout.strip(), "dirty": bool(dirty)}


def thread_pools() -> dict:
    """The thread pools of the frameworks loaded now and how their idle threads wait.

    numba's ``omp`` layer follows ``OMP_WAIT_POLICY`` and ``GOMP_SPINCOUNT``: PASSIVE makes
    idle workers sleep, so every parallel stage pays a wake-up, unless they spin a while
    first (``swishbench run`` sets a bounded spin, GOMP_SPINCOUNT=20000); ACTIVE keeps them
    spinning, which is faster alone and steals cores from any other pool."""
    import sys

    out = {"OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"), "GOMP_SPINCOUNT": os.environ.get("GOMP_SPINCOUNT"),
           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
           "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
           "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS")}
    numba = sys.modules.get("numba")
    if numba is not None:
        try:
            out["numba_threading_layer"] = numba.threading_layer()
        except ValueError:  # no parallel kernel has run yet
            out["numba_threading_layer"] = None
        out["numba_threads"] = numba.get_num_threads()
    if "torch" in sys.modules:
        out["torch_threads"] = sys.modules["torch"].get_num_threads()
    return out


def machine_info() -> dict:
    import numpy as np

    info = {
        "cpu": cpu_model(),
        "cpu_id": cpu_identity(),
        "logical_cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gpu": gpu_info(),
    }
    try:
        import numba

        info["numba"] = numba.__version__
        info["numba_threads"] = numba.config.NUMBA_NUM_THREADS
    except ImportError:
        pass
    info["thread_pools"] = thread_pools()  # only what the run actually loaded
    info["git"] = git_commit()
    return info
