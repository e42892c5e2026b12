"""One backend column of a scene: its runtimes (one per asset), warm-up, and the timed
rounds. Backends are measured in interleaved rounds (round 1 of every backend, then
round 2, ...) so that drift on a shared machine hits all of them alike."""

from __future__ import annotations

import time
import tracemalloc
from dataclasses import dataclass, field

import numpy as np

from swishbench.backends.placement import build_runtime, parse_placement
from swishbench.harness.players import AssetPlayers, drama_of
from swishbench.harness.scene import BackendSpec, Scene
from swishbench.harness.timing import Samples, calibrate, summarize, time_step, timer_overhead, warm_up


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
    host_peak_bytes: int = 0
    samples: dict[str, Samples] = field(default_factory=dict)  # step -> samples over all rounds
    reps: dict[str, int] = field(default_factory=dict)
    timer_overhead: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.spec.name

    def steps(self) -> list[str]:
        """The steps of the frame (stages and transfers) over all assets, in order, then 'frame'."""
        names: list[str] = []
        for rt in self.runtimes.values():
            for name, _ in rt.stage_sequence():
                if name not in names:
                    names.append(name)
        return names + ["frame"]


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
    tracemalloc.start()
    t0 = time.perf_counter()
    for ap in players:
        col.runtimes[ap.asset] = build_runtime(models[ap.asset], placement, ap.count, dtype=col.dtypes,
                                               drama=drama_of(ap, scene), decay=scene.runtime.decay,
                                               options=spec.options, layout=ap.layout)
        col.pools[ap.asset] = pools[ap.asset]
    col.build_s = time.perf_counter() - t0
    col.host_peak_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return col


def _set_frame(col: BackendColumn, r: int) -> None:
    for asset, rt in col.runtimes.items():
        pool = col.pools[asset]
        rt.set_rotations(pool[r % len(pool)])


def _step_callable(col: BackendColumn, step: str):
    """Run ``step`` for every asset runtime that has it (one scene-wide sample)."""
    if step == "frame":
        calls = [rt.frame for rt in col.runtimes.values()]
    else:
        sequences = [dict(rt.stage_sequence()) for rt in col.runtimes.values()]
        calls = [seq[step] for seq in sequences if step in seq]

    def run():
        for c in calls:
            c()

    return run


def _synchronize(col: BackendColumn) -> None:
    for rt in col.runtimes.values():
        rt.synchronize()


def _timer(col: BackendColumn):
    return next(iter(col.runtimes.values())).timer()


def warm_up_column(col: BackendColumn, frames: int) -> None:
    """Untimed frames (compilation, caches, CUDA-graph capture); reported as their own line."""
    for r in range(frames):
        _set_frame(col, r)
        col.warmup_s += warm_up(_step_callable(col, "frame"), lambda: _synchronize(col), 1)
    for step in col.steps()[:-1]:  # every step once on its own too (mixed placements' transfers)
        warm_up(_step_callable(col, step), lambda: _synchronize(col), 1)
    # JIT/compile/capture seconds since construction (numba compiles there, graphs here).
    col.compile_s = sum(rt.compile_seconds() for rt in col.runtimes.values())
    col.timer_overhead = timer_overhead(_timer(col))


def calibrate_column(col: BackendColumn, scene: Scene, rounds: int) -> None:
    """Repetitions per step and round, from one untimed-for-statistics estimate."""
    m = scene.measure
    timer = _timer(col)
    for step in col.steps():
        est = time_step(_step_callable(col, step), timer, 2, before=lambda r: _set_frame(col, r)).device_s
        col.reps[step] = calibrate(float(np.median(est)), m.min_time_s, max(1, m.min_reps // rounds),
                                   max(1, m.max_reps // rounds))


def measure_round(col: BackendColumn, offset: int) -> None:
    timer = _timer(col)
    for step in col.steps():
        got = time_step(_step_callable(col, step), timer, col.reps[step],
                        before=lambda r: _set_frame(col, offset + r))
        col.samples.setdefault(step, Samples()).extend(got)


def step_stats(col: BackendColumn, stage_players: dict[str, int], total_players: int) -> list[dict]:
    rows = []
    for step, samples in col.samples.items():
        players = stage_players.get(step, total_players)
        where = col.placement.get(step) or (step.split()[-1] if step.startswith("transfer") else
                                            "+".join(dict.fromkeys(col.placement.values())))
        st = summarize(samples.device_s)
        thread = summarize(samples.thread_s)
        rows.append({"stage": step, "device": where, "players": int(players),
                     "per_player_us": st["median_us"] / players, **st,
                     "thread_median_us": thread["median_us"], "thread_per_player_us": thread["median_us"] / players})
    return rows


def run_rounds(columns: list[BackendColumn], scene: Scene, progress=None) -> None:
    """Warm up and calibrate each column, then measure in interleaved rounds."""
    m = scene.measure
    for col in columns:
        warm_up_column(col, m.warmup)
        calibrate_column(col, scene, m.rounds)
    offset = 0
    for r in range(m.rounds):
        for col in columns:
            measure_round(col, offset)
            if progress:
                progress(r, col)
        offset += 1


def gpu_peaks(columns: list[BackendColumn]) -> dict:
    """Peak device memory from the frameworks that ran on a GPU (torch caching allocator,
    warp mempool), in bytes."""
    import sys

    out = {}
    devices = {parse_placement(w) for c in columns for w in c.placement.values()}
    if ("torch", "cuda") in devices and "torch" in sys.modules:
        out["torch_max_allocated_bytes"] = int(sys.modules["torch"].cuda.max_memory_allocated())
        out["torch_max_reserved_bytes"] = int(sys.modules["torch"].cuda.max_memory_reserved())
    if ("warp", "cuda") in devices and "warp" in sys.modules:
        wp = sys.modules["warp"]
        high = getattr(wp, "get_mempool_used_mem_high", None)
        if high is not None:
            out["warp_mempool_high_bytes"] = int(high("cuda:0"))
    return out
