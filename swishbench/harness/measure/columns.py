"""One backend column of a scene: its runtimes (one per asset), warm-up, and the timed
rounds. Backends are measured in interleaved rounds (round 1 of every backend, then
round 2, ...) so that drift on a shared machine hits all of them alike.

Every column has the same frame boundary: the steps are ``upload`` (the frame's bone
rotations from the host: validation, staging, the copy to the device), the stages (and a
mixed placement's transfers) and ``frame`` (upload + the whole frame, as a game runs it).
Stage steps get their input poses set untimed before each sample; ``upload`` and
``frame`` set their own. See :mod:`swishbench.harness.measure.timing` for what each sample is.
"""

from __future__ import annotations

import time
import tracemalloc
from dataclasses import dataclass, field

import numpy as np

from swishbench.backends.placement import build_runtime, parse_placement, prepare_runtime
from swishbench.harness.measure import device_memory
from swishbench.harness.measure.timing import (
    KINDS,
    Samples,
    calibrate,
    hold_seconds,
    inner_calls,
    latency_step,
    summarize,
    time_step,
    timer_overhead,
    warm_up,
)
from swishbench.harness.scene.players import AssetPlayers, drama_of
from swishbench.harness.scene.spec import BackendSpec, Scene

UPLOAD, FRAME = "upload", "frame"
SAMPLE_DIGITS = 4  # raw samples are kept in us to 0.1 ns


@dataclass
class StepPlan:
    """How one step is sampled: calls per sample, device hold, samples per round."""

    inner: int = 1
    hold_s: float = 0.0
    reps: int = 1


@dataclass
class BackendColumn:
    spec: BackendSpec
    placement: dict[str, str]
    dtypes: dict[str, str]
    runtimes: dict[str, object] = field(default_factory=dict)  # asset -> Runtime
    pools: dict[str, list[np.ndarray]] = field(default_factory=dict)  # asset -> rotation frames
    build_s: float = 0.0
    warmup_s: float = 0.0
    compile_s: float = 0.0
    prepare_s: float = 0.0  # compile ahead of construction (Backend.prepare), part of compile_s
    host_peak_bytes: int = 0
    samples: dict[str, Samples] = field(default_factory=dict)  # step -> samples over all rounds
    plans: dict[str, StepPlan] = field(default_factory=dict)
    timer_overhead: dict = field(default_factory=dict)
    memory: dict = field(default_factory=dict)  # device memory of this column alone
    calls: int = 0  # rotates the input poses of upload/frame samples

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def on_gpu(self) -> bool:
        return any(parse_placement(w)[1] != "cpu" for w in self.placement.values())

    def steps(self) -> list[str]:
        """upload, the steps of the frame (stages and transfers) over all assets in order, frame.
        A stage only some assets' runtimes run (dynamics) keeps its place in the frame's order."""
        from swishbench.backends.base import DYNAMICS

        names: list[str] = []
        for rt in self.runtimes.values():
            for name, _ in rt.stage_sequence():
                if name not in names:
                    names.append(name)
        if DYNAMICS in names and "inference" in names:
            names.remove(DYNAMICS)
            names.insert(names.index("inference") + 1, DYNAMICS)
        return [UPLOAD] + names + [FRAME]

    @property
    def first(self):
        return next(iter(self.runtimes.values()))


def resolve_dtypes(spec: BackendSpec, scene: Scene) -> dict[str, str]:
    """The precision of each 'backend:device' of a placement (the numpy reference is float64)."""
    places = dict.fromkeys(spec.stage_placement().values())
    out = {}
    for where in places:
        if isinstance(spec.precision, dict) and where in spec.precision:
            out[where] = spec.precision[where]
        elif isinstance(spec.precision, str):
            out[where] = spec.precision
        else:
            out[where] = "float64" if parse_placement(where)[0] == "numpy" else scene.runtime.precision
    return out


def build_column(spec: BackendSpec, scene: Scene, players: list[AssetPlayers], models: dict, pools: dict) -> BackendColumn:
    placement = spec.stage_placement()
    col = BackendColumn(spec, placement, resolve_dtypes(spec, scene))
    for ap in players:  # compile first: tracing host memory (below) slows a JIT's compile ~3x
        col.prepare_s += prepare_runtime(models[ap.asset], placement, ap.count, dtype=col.dtypes,
                                         drama=drama_of(ap, scene), decay=scene.runtime.decay,
                                         options=spec.options, layout=ap.layout)
    tracemalloc.start()
    t0 = time.perf_counter()
    for ap in players:
        col.runtimes[ap.asset] = build_runtime(models[ap.asset], placement, ap.count, dtype=col.dtypes,
                                               drama=drama_of(ap, scene), decay=scene.runtime.decay,
                                               options=spec.options, layout=ap.layout, overlap=spec.overlap)
        col.pools[ap.asset] = pools[ap.asset]
    col.build_s = time.perf_counter() - t0
    col.host_peak_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return col


def _set_frame(col: BackendColumn, r: int) -> None:
    """Fresh poses for the next sample (untimed), sent to the device now: a runtime that
    would leave their copy to its frame graph must not put it in a stage's time."""
    for asset, rt in col.runtimes.items():
        pool = col.pools[asset]
        rt.set_rotations(pool[r % len(pool)])
        rt.send_staged()


def _step_callable(col: BackendColumn, step: str):
    """Run ``step`` for every asset runtime that has it (one scene-wide call)."""
    if step in (UPLOAD, FRAME):
        rts = list(col.runtimes.values())
        pools = [col.pools[a] for a in col.runtimes]

        def run():
            col.calls += 1
            for rt, pool in zip(rts, pools):
                rt.set_rotations(pool[col.calls % len(pool)])
                if step == FRAME:
                    rt.frame()

        return run
    sequences = [dict(rt.stage_sequence()) for rt in col.runtimes.values()]
    calls = [seq[step] for seq in sequences if step in seq]

    def run():
        for c in calls:
            c()

    return run


def _before(col: BackendColumn, step: str):
    """Untimed work before a sample: stage steps get fresh input poses."""
    if step in (UPLOAD, FRAME):
        return None
    return lambda r: _set_frame(col, r)


def _synchronize(col: BackendColumn) -> None:
    for rt in col.runtimes.values():
        rt.synchronize()


def _timer(col: BackendColumn, step: str):
    return col.first.timer(step)


def warm_up_column(col: BackendColumn, frames: int) -> None:
    """Untimed frames (compilation, caches, CUDA-graph capture); reported as their own line."""
    for r in range(frames):
        _set_frame(col, r)
        col.warmup_s += warm_up(_step_callable(col, FRAME), lambda: _synchronize(col), 1)
    for step in col.steps()[:-1]:  # every step once on its own too (per-stage graphs, transfers)
        _set_frame(col, 0)
        warm_up(_step_callable(col, step), lambda: _synchronize(col), 2)
    # JIT/compile/capture seconds since construction (numba compiles there, graphs here).
    col.compile_s = col.prepare_s + sum(rt.compile_seconds() for rt in col.runtimes.values())


def calibrate_column(col: BackendColumn, scene: Scene, rounds: int) -> None:
    """Calls per sample, device hold and samples per round of each step, from a short
    estimate that is not kept."""
    m = scene.measure
    for step in col.steps():
        timer = _timer(col, step)
        est = time_step(_step_callable(col, step), timer, 3, before=_before(col, step))
        device, issue = float(np.median(est.device_s)), float(np.median(est.thread_s))
        inner = inner_calls(device, timer.min_sample_s)
        hold = hold_seconds(issue, inner) if timer.kind == "events" else 0.0
        reps = calibrate(device * inner, m.min_time_s, max(1, m.min_reps // rounds), max(1, m.max_reps // rounds))
        col.plans[step] = StepPlan(inner, hold, reps)
    frame = col.plans[FRAME]
    col.timer_overhead = timer_overhead(_timer(col, FRAME), 200, inner=frame.inner)
    col.timer_overhead["inner"] = frame.inner


def measure_round(col: BackendColumn, offset: int, cold: bool, latency: bool) -> None:
    for step in col.steps():
        plan, timer, run = col.plans[step], _timer(col, step), _step_callable(col, step)
        before = _before(col, step)
        shifted = (lambda r: before(offset + r)) if before else None
        got = time_step(run, timer, plan.reps, before=shifted, inner=plan.inner, hold_s=plan.hold_s)
        if latency:
            got.extend(latency_step(run, lambda: _synchronize(col), plan.reps, before=shifted))
        if cold:  # the flush, then the same hold: the device is busy when the sample starts
            got.extend(time_step(run, timer, plan.reps, before=shifted, cold=True, hold_s=plan.hold_s))
        col.samples.setdefault(step, Samples()).extend(got)


def _where(col: BackendColumn, step: str) -> str:
    if step in col.placement:
        return col.placement[step]
    if step.startswith("transfer"):
        return step.split()[-1]
    return "+".join(dict.fromkeys(col.placement.values()))


def step_labels(col: BackendColumn, step: str) -> dict:
    """What a step's figures are: how it ran, by which timer, how many launches."""
    rt = col.first
    timer = _timer(col, step)
    launches = None
    if step not in (UPLOAD, FRAME) and not step.startswith("transfer"):
        counts = [r.launches(step) for r in col.runtimes.values() if step in dict(r.stage_sequence())]
        launches = None if any(c is None for c in counts) else int(sum(counts))
    mode = "host" if step == UPLOAD else rt.step_mode(step)
    return {"mode": mode, "timer": "cuda-events" if timer.kind == "events" else "wall", "launches": launches}


def step_stats(col: BackendColumn, stage_players: dict[str, int], total_players: int) -> list[dict]:
    rows = []
    for step, samples in col.samples.items():
        players = stage_players.get(step, total_players)
        plan = col.plans[step]
        st = summarize(samples.device_s)
        thread, process = summarize(samples.thread_s), summarize(samples.process_s)
        row = {"stage": step, "device": _where(col, step), "players": int(players),
               "per_player_us": st["median_us"] / players, **st, "inner": plan.inner,
               "hold_us": 1e6 * plan.hold_s, **step_labels(col, step),
               "thread_median_us": thread["median_us"], "thread_per_player_us": thread["median_us"] / players,
               "process_median_us": process["median_us"], "process_per_player_us": process["median_us"] / players}
        for kind in ("latency", "cold"):
            if samples.of(kind):
                s = summarize(samples.of(kind))
                row.update({f"{kind}_median_us": s["median_us"], f"{kind}_iqr_us": s["iqr_us"],
                            f"{kind}_per_player_us": s["median_us"] / players})
        row["samples_us"] = {kind: [round(1e6 * v, SAMPLE_DIGITS) for v in samples.of(kind)]
                             for kind in KINDS if samples.of(kind)}
        rows.append(row)
    return rows


def run_rounds(columns: list[BackendColumn], scene: Scene, progress=None) -> None:
    """Measure already warmed-up and calibrated columns in interleaved rounds."""
    m = scene.measure
    cold = m.cold_cache
    offset = 0
    for r in range(m.rounds):
        for col in columns:
            measure_round(col, offset, cold=cold, latency=col.on_gpu)
            if progress:
                progress(r, col)
        offset += 1


def prepare_columns(specs, scene: Scene, players, models, pools) -> list[BackendColumn]:
    """Build, warm up and calibrate each column in turn, each with its own device memory:
    the framework's allocator and the device's free memory before it is built and after it
    has run (so a column's figure is its own, not the process's)."""
    columns = []
    for spec in specs:
        before = device_memory.snapshot()
        col = build_column(spec, scene, players, models, pools)
        warm_up_column(col, scene.measure.warmup)
        calibrate_column(col, scene, scene.measure.rounds)
        _synchronize(col)
        col.memory = device_memory.delta(before, device_memory.snapshot())
        columns.append(col)
    return columns
