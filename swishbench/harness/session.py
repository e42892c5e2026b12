"""The scene session: one scene prepared, its artifacts ensured and its columns measured
(what `swishbench run` prints; sweep, stress, plan and the gate's worker build on it).

Order of work: validate the scene and every backend placement (availability, devices,
dtypes) before anything is built; bake and train only the scene's assets (cached);
build each backend's runtimes (one per asset, with the layout its players need); warm
up; time in interleaved rounds; measure accuracy; assemble the ``swishbench.run/2``
result (see :mod:`swishbench.harness.records.schema`).
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swishbench.backends.base import CapabilityError
from swishbench.backends.placement import parse_placement
from swishbench.backends.registry import get_backend, list_backends, probe
from swishbench.errors import ConfigError
from swishbench.harness.measure import accuracy as acc_mod
from swishbench.harness.measure import calibration, device_memory, memory_model, process_memory, roofline
from swishbench.harness.measure.columns import prepare_columns, run_rounds, step_stats
from swishbench.harness.records.schema import SCHEMA_ID as SCHEMA
from swishbench.harness.scene import artifacts
from swishbench.harness.scene.players import asset_players, drama_of, pose_frames, stage_players
from swishbench.harness.scene.spec import BackendSpec, Scene, assets_config
from swishbench.harness.stats import cost_fit
from swishbench.machine import machine_info


def auto_backends() -> list[BackendSpec]:
    """The embedded default: every available backend on the CPU (numpy float64, others float32)."""
    out = []
    for info in list_backends():
        if info.available and "cpu" in info.devices and "inference" in info.stages:
            dtype = "float64" if info.name == "numpy" else ("float32" if "float32" in info.dtypes else info.dtypes[0])
            out.append(BackendSpec(placement=f"{info.name}:cpu", precision=dtype))
    return out


def select_backends(scene: Scene, only: list[str] | None) -> list[BackendSpec]:
    specs = auto_backends() if scene.backends == "auto" else list(scene.backends)
    if only:
        names = {s.name: s for s in specs}
        unknown = [o for o in only if o not in names]
        if unknown:
            raise ConfigError(f"--backends: unknown backend column '{unknown[0]}'; the scene has: {', '.join(names)}")
        specs = [names[o] for o in only]
    return specs


def validate_backends(specs: list[BackendSpec], scene: Scene, source) -> None:
    """Every placement's backend exists, is available, has the device and dtype: fail before any work."""
    from swishbench.harness.measure.columns import resolve_dtypes

    for i, spec in enumerate(specs):
        dtypes = resolve_dtypes(spec, scene)
        for stage, where in spec.stage_placement().items():
            backend, device = parse_placement(where)
            info = probe(backend)  # raises for an unknown name, listing the known ones
            if not info.available:
                raise ConfigError(f"{source}: key 'backends.{i}.placement' ({stage}): backend '{backend}' is "
                                  f"unavailable: {info.reason}")
            try:
                get_backend(backend).require(stage, device, dtypes[where])
            except CapabilityError as e:
                raise ConfigError(f"{source}: key 'backends.{i}.placement' ({stage}): {e}") from None
        check_options(spec, f"{source}: key 'backends.{i}.options")


def check_options(spec: BackendSpec, where: str) -> None:
    """A column's options name backends it places stages on, and only options their
    runtimes declare (``Runtime.OPTIONS``): refused when the scene is loaded, before any
    bake, not when the runtime is built after it."""
    placed = {parse_placement(p)[0] for p in spec.stage_placement().values()}
    for name, opts in spec.options.items():
        if name not in placed:
            raise ConfigError(f"{where}.{name}': the column places no stage on backend '{name}' "
                              f"(it uses {', '.join(sorted(placed))})")
        runtime_class = get_backend(name).runtime_class
        problem = runtime_class.unknown_options(opts) if runtime_class is not None else None
        if problem:
            raise ConfigError(f"{where}.{name}': {problem}")


@dataclass
class Prepared:
    scene: Scene
    source: Path
    cfg: object
    specs: list[BackendSpec]
    root: Path


def prepare(scene: Scene, source: Path, only: list[str] | None = None, root: Path | None = None,
            check_backends: bool = True) -> Prepared:
    """Everything that can fail on a bad spec, checked before any bake or run
    (``check_backends=False``: plan only, where a backend missing here is reported, not fatal)."""
    cfg = assets_config(scene, source)
    specs = select_backends(scene, only)
    if not specs:
        raise ConfigError(f"{source}: no backend to run (key 'backends')")
    if check_backends:
        validate_backends(specs, scene, source)
    for ap in asset_players(scene):
        drama_of(ap, scene)
    root = Path(root or scene.scene.artifacts or artifacts.default_root())
    return Prepared(scene, source, cfg, specs, root)


def ensure_artifacts(p: Prepared, bake_progress=None, train_progress=None,
                     dynamics_progress=None) -> dict[str, artifacts.AssetArtifacts]:
    out = {}
    for asset in p.scene.assets():
        out[asset] = artifacts.ensure(
            p.cfg, asset, p.root,
            bake_progress=(lambda d, t, a=asset: bake_progress(a, d, t)) if bake_progress else None,
            train_progress=(lambda e, t, tr, va, a=asset: train_progress(a, e, t)) if train_progress else None,
            dynamics_progress=(lambda i, n, loss, a=asset: dynamics_progress(a, i, n)) if dynamics_progress else None)
    return out


@dataclass
class SceneData:
    """What a run reads or measures once, for all its sweep points: the models, the held-out
    poses, the joint limits, this machine's rates, and accuracy per (column, asset, outputs)."""

    models: dict
    evals: dict
    dims: dict
    limits: object
    rates: dict
    accuracy: dict
    probes: dict = field(default_factory=dict)  # roofline.cpu_rates's probes, shared by its calls


def load_scene_data(p: Prepared, arts: dict, rates: dict | None = None) -> SceneData:
    """Models, held-out poses and dimensions of the scene's assets; ``rates``: the machine
    rates measured already (a sweep measures them once), else measured here."""
    from swishbench.pipeline.bake.bakefile import read_limits
    from swishbench.pipeline.learn.evaluate import dynamic_set, load_eval_set
    from swishbench.pipeline.learn.model import load_model

    assets = p.scene.assets()
    models = {a: load_model(arts[a].model) for a in assets}
    animated = any(g.poses == "animation" for g in p.scene.players)
    rates = {} if rates is None else rates
    if not skip_rates() and "cuda" not in rates and any(parse_placement(w)[1] == "cuda" for spec in p.specs
                                   for w in spec.stage_placement().values()):
        rates["cuda"] = roofline.cuda_rates()  # before any column, so its memory is in none of them
    evals = {a: load_eval_set(arts[a].bake) for a in assets}
    for a in dict.fromkeys(g.asset for g in p.scene.players if g.dynamics):  # for the dynamic accuracy
        evals[a]["dynamic"] = dynamic_set(arts[a].bake, split=1) if models[a].dynamics is not None else None
    return SceneData(models, evals,
                     {a: memory_model.AssetDims.from_model(m) for a, m in models.items()},
                     read_limits(arts[assets[0]].bake) if animated else None, rates, {})


def _accuracy(data: SceneData, col, ap, decay: float) -> dict:
    """One asset's accuracy for a column: it does not depend on the player count, so a
    sweep computes it once per (column, asset, outputs the scene uses, decay)."""
    dynamic = ap.layout.dynamic > 0 and data.evals[ap.asset].get("dynamic") is not None
    key = (col.name, tuple(sorted(col.dtypes.items())), ap.asset, ap.layout.mesh > 0, ap.layout.normals > 0, decay,
           dynamic)
    if key not in data.accuracy:
        model, evals = data.models[ap.asset], data.evals[ap.asset]
        acc = acc_mod.asset_accuracy(model, evals, col.placement, col.dtypes, col.spec.options, key[3], key[4], decay)
        if dynamic:
            acc["dynamic"] = acc_mod.dynamic_accuracy(model, evals["dynamic"], col.placement, col.dtypes,
                                                      col.spec.options)
        data.accuracy[key] = acc
    return data.accuracy[key]


def placement_threads(where: str, options: dict) -> int:
    """Threads the backend of ``where`` ('backend:device') computes a stage with, on the CPU."""
    import sys

    backend, device = parse_placement(where)
    if device != "cpu":
        return 0
    if backend == "numba" and "numba" in sys.modules:
        return int((options.get("numba") or {}).get("threads") or sys.modules["numba"].get_num_threads())
    if backend == "torch" and "torch" in sys.modules:
        return int(sys.modules["torch"].get_num_threads())
    return 1  # numpy (OPENBLAS_NUM_THREADS=1 in a run), warp's CPU device, plugins unless they say


def skip_rates() -> bool:
    """``SWISHBENCH_SKIP_RATES=1``: no machine-rate probes, rooflines left empty (the gate
    sets it: its processes compare times, and the probes cost seconds each)."""
    import os

    return os.environ.get("SWISHBENCH_SKIP_RATES", "") not in ("", "0")


def rates_for(data: SceneData, where: str, options: dict) -> tuple[str, dict | None]:
    """The machine rates a step placed at ``where`` is compared with (measured once a run)."""
    if skip_rates():
        return "", None
    backend, device = parse_placement(where)
    if device == "cuda":
        return "cuda", data.rates.get("cuda")
    threads = placement_threads(where, options)
    key = f"cpu:{threads}:{backend}"
    if key not in data.rates:
        dtypes = ("float32", "float64") + (("float16", "bfloat16") if backend == "torch" else ())
        data.rates[key] = roofline.cpu_rates(threads, dtypes, fork_join=backend == "numba", measured=data.probes)
    return key, data.rates[key]


def _roofline_rows(data: SceneData, col, stages: list[dict], work: dict) -> None:
    rt = col.first
    precision = rt.compute_precision()
    for row in stages:
        step = row["stage"]
        if step not in work:
            continue
        places = [col.placement[step]] if step in col.placement else list(dict.fromkeys(col.placement.values()))
        where = next((w for w in places if "cuda" in w), places[0])  # a mixed frame: against its GPU
        key, rates = rates_for(data, where, col.spec.options)
        launches = row.get("launches")
        if step == "frame":
            counts = [s.get("launches") for s in stages if s["stage"] in work and s["stage"] != "frame"]
            launches = None if any(c is None for c in counts) else sum(counts)
        prec = precision.get(step) or precision.get("deform") or next(iter(precision.values()), None)
        row["roofline"] = roofline.fractions(work, step, row["median_us"], rates, prec, launches, row["mode"])
        if row["roofline"]:
            row["roofline"]["rates"] = key


def measure_scene(p: Prepared, data: SceneData, scene: Scene | None = None, progress=None) -> list[dict]:
    """One measurement of ``scene`` (default: the prepared one) on every backend column."""
    scene = scene or p.scene
    players = asset_players(scene)
    models, evals, dims = data.models, data.evals, data.dims
    pools = {ap.asset: pose_frames(ap, evals[ap.asset]["rotations"], data.limits, scene.measure.pose_frames, seed=i)
             for i, ap in enumerate(players)}
    columns = prepare_columns(p.specs, scene, players, models, pools)
    run_rounds(columns, scene, progress=progress)
    counts = stage_players(players)
    results = []
    for col in columns:
        stages = step_stats(col, counts, scene.total_players)
        main_dtype = col.dtypes[col.placement["deform"]]
        _roofline_rows(data, col, stages, roofline.scene_work(models, players, main_dtype, scene.runtime.decay))
        tracked = [{"name": a.name, "single_bytes": a.single_bytes, "count": a.count, "total_bytes": a.total_bytes}
                   for rt in col.runtimes.values() for a in rt.allocations.entries]
        check = memory_model.check_tracked(expected_rows(scene, col, dims, main_dtype), tracked)
        accuracy = None
        if scene.measure.accuracy:
            parts = [_accuracy(data, col, ap, scene.runtime.decay) for ap in players
                     if len(evals[ap.asset]["rotations"])]
            accuracy = acc_mod.combine(parts) if parts else None
        sides = overlap_sides(col, stages)
        results.append({
            "name": col.name, "device": "+".join(dict.fromkeys(col.placement.values())),
            "placement": col.placement, "precision": col.dtypes, "options": col.spec.options,
            "compute_precision": col.first.compute_precision(),
            "stages": stages, "allocations": merge_allocations(tracked), "memory_check": check,
            "device_memory": device_memory_rows(col, tracked),
            "accuracy": accuracy, "compile_s": col.compile_s, "warmup_s": col.warmup_s, "build_s": col.build_s,
            "timer_overhead_us": col.timer_overhead, "host_peak_bytes": col.host_peak_bytes,
            "overlap": sides, "notes": backend_notes(col, sides),
        })
    roofline.release_buffers(data.probes)
    return results


def device_memory_rows(col, tracked: list[dict]) -> dict | None:
    """The column's own device memory (see :mod:`swishbench.harness.measure.device_memory`) beside
    what its runtimes tracked on the device; None for a CPU-only column."""
    if not col.on_gpu or not col.memory:
        return None
    def on_gpu(name: str) -> bool:  # a mixed placement names each part's buffers "... [backend:device]"
        part = name.rsplit(" [", 1)[1].rstrip("]") if name.endswith("]") else None
        return "host" not in name and (part is None or parse_placement(part)[1] != "cpu")

    on_device = sum(a["total_bytes"] for a in tracked if on_gpu(a["name"]))
    out = dict(col.memory)
    out["tracked_bytes"] = int(on_device)
    if "allocated" in out:  # live allocator bytes the runtimes did not track (compiled graphs' buffers, ...)
        out["untracked_bytes"] = int(out["allocated"] - on_device)
    return out


def expected_rows(scene, col, dims, dtype) -> list:
    """What the column's runtimes must have allocated per player. One backend: the scene's
    memory model in its precision. A mixed placement: each part's buffers (those of the
    stages placed there) in the part's precision. The DB is left out: its layout is the
    backend's own (torch keeps the codebook dequantised)."""
    if all(not hasattr(rt, "parts") for rt in col.runtimes.values()):
        rows = memory_model.memory_model(scene, dims, precision=dtype, texture_format="native", major_only=False)
        return [r for r in rows if r.key != "db"]
    rows = []
    for asset, rt in col.runtimes.items():
        for where, part in rt.parts.items():
            rows += memory_model.runtime_rows(part.layout, dims[asset], col.dtypes[where], scene.runtime.decay)
    return rows




def overlap_sides(col, stages: list[dict]) -> dict | None:
    """An overlapped column's two sides, each step timed alone (medians): the issuing
    thread's (the upload, the inference, the transfers: host work, the copies' API calls
    included) and the device parts' stages, beside the overlapped frame. ``hidden_us`` is
    how much the overlap hid (host + device - frame; 0 or less: nothing)."""
    if not col.spec.overlap:
        return None
    host_steps = [r for r in stages if r["stage"] in ("upload", "inference") or r["stage"].startswith("transfer")]
    device_steps = [r for r in stages if r not in host_steps and r["stage"] != "frame"]
    host = sum(r["median_us"] for r in host_steps)
    device = sum(r["median_us"] for r in device_steps)
    frame = next(r for r in stages if r["stage"] == "frame")
    return {"host_us": host, "device_us": device, "frame_us": frame["median_us"],
            "hidden_us": host + device - frame["median_us"], "frame_per_player_us": frame["per_player_us"],
            "host_steps": [r["stage"] for r in host_steps], "device_steps": [r["stage"] for r in device_steps]}


def backend_notes(col, sides: dict | None = None) -> str:
    notes = []
    if any(parse_placement(w) == ("warp", "cpu") for w in col.placement.values()):
        notes.append("warp on CPU runs one thread")
    if sides:
        notes.append(f"overlapped: the device frame N under the host inference of N+1, outputs one frame late; frame "
                     f"{sides['frame_us']:.1f} us against host {sides['host_us']:.1f} us (upload, inference, "
                     f"transfers) + device {sides['device_us']:.1f} us timed alone ({sides['hidden_us']:.1f} us "
                     "hidden)")
    return "; ".join(notes)


def merge_allocations(tracked: list[dict]) -> list[dict]:
    """Tracked allocations of all the column's runtimes, equal names and sizes merged."""
    merged: dict[tuple[str, int], dict] = {}
    for a in tracked:
        key = (a["name"], a["single_bytes"])
        m = merged.setdefault(key, {"name": a["name"], "single_bytes": a["single_bytes"], "count": 0, "total_bytes": 0})
        m["count"] += a["count"]
        m["total_bytes"] += a["total_bytes"]
    return list(merged.values())


def run(p: Prepared, arts: dict, sweep: list[int] | None = None, progress=None) -> dict:
    t0 = time.perf_counter()
    scene = p.scene
    data = load_scene_data(p, arts)
    points = []
    for n in sweep or []:
        points.append({"players": n, "backends": measure_scene(p, data, scene.with_players(n), progress)})
    own = next((pt["backends"] for pt in points if pt["players"] == scene.total_players), None)
    backends = own if own is not None else measure_scene(p, data, scene, progress)
    mm = memory_model.memory_model(scene, data.dims)
    calibration_samples = calibration.calibration_samples_us()
    result = {
        "schema": SCHEMA,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info() | {"backend_versions": {b.name: b.version for b in list_backends() if b.available},
                                     "calibration_us": float(np.median(calibration_samples)),
                                     "calibration_samples_us": calibration_samples},
        "scene": {"name": scene.scene.name, "source": str(p.source), "players": scene.total_players,
                  "assets": scene.assets(), "spec": scene.model_dump(mode="json")},
        "artifacts": [a.as_dict() for a in arts.values()],
        "memory_model": {"rows": [r.as_dict() for r in mm], "total_bytes": memory_model.total_bytes(mm),
                         "texture_format": scene.runtime.textures.format, "precision": scene.runtime.precision},
        "backends": backends,
        "rates": data.rates,
        "process_memory": {"rss_peak_bytes": process_memory.rss_peak_bytes(), **device_memory.snapshot()},
        "wall_s": 0.0,
    }
    if points:
        result["sweep"] = points
        result["cost_fit"] = cost_fit.fit_sweep(points)
    result["wall_s"] = time.perf_counter() - t0
    return result
