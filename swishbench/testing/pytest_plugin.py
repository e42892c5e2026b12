"""pytest-benchmark integration: time swishbench stages inside any project's pytest.

Registered as a pytest plugin (entry point ``pytest11``: ``swishbench``); it imports no
framework until a fixture is used, and it needs pytest-benchmark only when one is. The
fixtures::

    def test_my_backend_deform(swishbench_stage):
        swishbench_stage("deform", backend="mybackend", device="cpu", dtype="float32", players=93)

``swishbench_stage(stage, backend, device="cpu", dtype="float32", players=93, mesh="1k",
model=None, decay=0.25, rounds=None, seed=0)`` builds a runtime (a fresh synthetic model by
default; ``model=`` a path to a trained model file), warms it up, and times ``stage``
(one of inference, deform, select, unpack, upload, frame) through
``benchmark.pedantic``: before every round the input poses rotate, untimed (a GPU runtime
also gets its queue held full there), and each round is timed by **the runtime's own
timer** (CUDA events on a GPU; a host clock after a synchronise on a CPU), not by the host
clock after a launch. ``extra_info`` gets the column, stage, players, per-player
microseconds (median), device, dtype, the tracked allocations and the accuracy against
the float64 reference on the same inputs; ``swishbench compare`` reads the JSON of
``pytest --benchmark-json``.

pytest-benchmark's own flags work on these tests: the fixture depends on pytest-benchmark's
``benchmark`` fixture in its signature, so a test using ``swishbench_stage`` is a benchmark
at collection. ``--benchmark-only`` runs it (and skips the tests that are not benchmarks),
``--benchmark-skip`` skips it before any runtime is built, ``--benchmark-autosave`` saves the
run to pytest-benchmark's history (``.benchmarks/``) and ``--benchmark-compare`` compares a
run against that history. Without pytest-benchmark (or with ``-p no:benchmark``) a test
using ``swishbench_stage`` skips, saying that pytest-benchmark is not installed.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

STEPS = ("inference", "deform", "select", "unpack", "upload", "frame")
HOLD_S = 2e-4  # device busy-wait before a GPU round: longer than the host's issue time


class RuntimeClock:
    """A pytest-benchmark timer whose readings come from a runtime's timer: the first
    call of a round marks the start, the second the end and returns the round's seconds
    (so that ``end - start`` is the runtime timer's time)."""

    def __init__(self, timer):
        self.timer, self.started = timer, False

    def __call__(self) -> float:
        if not self.started:
            self.started = True
            self.timer.start()
            return 0.0
        self.started = False
        self.timer.end()
        return self.timer.elapsed()


def _accuracy(rt, model, stage: str, q) -> dict:
    """The stage's outputs against the float64 reference on the round's inputs."""
    from swishbench.kernels import numpy_runtime as ref

    rt.synchronize()
    w = ref.inference(q, model, rt.drama)
    out = {}
    if stage in ("inference", "frame") and rt.has_buffer("weights"):
        out["weights_rel_error"] = float(np.abs(rt.read("weights") - w).max() / max(np.abs(w).max(), 1e-30))
    if stage in ("deform", "frame") and rt.has_buffer("positions"):
        pos, _ = ref.deform(rt.read("weights") if stage == "deform" else w, q, model)
        out["positions_max_error_mm"] = float(1e3 * np.abs(rt.read("positions") - pos).max())
    return out


def _build(backend, device, dtype, players, model, decay):
    from swishbench.backends import get_backend

    return get_backend(backend).runtime(model, device, dtype, players, decay=decay)


def _stage_runner(benchmark):
    """The callable that ``swishbench_stage`` gives a test, timing through ``benchmark``."""

    def run(stage: str, backend: str, device: str = "cpu", dtype: str = "float32", players: int = 93,
            mesh: str = "1k", model=None, decay: float = 0.25, rounds: int | None = None, seed: int = 0):
        if stage not in STEPS:
            raise ValueError(f"swishbench_stage: unknown stage {stage!r}; stages: {', '.join(STEPS)}")
        # As `swishbench run` does, unless the environment says otherwise: idle OpenMP threads
        # sleep, numpy's BLAS runs one thread (pools of several backends share the cores).
        from swishbench.thread_env import apply_thread_env

        thread_env = apply_thread_env()
        from swishbench.backends import get_backend
        from swishbench.backends.base import CapabilityError
        from swishbench.testing.models import random_model, random_rotations

        try:
            get_backend(backend).require("inference", device, dtype)
        except CapabilityError as e:
            pytest.skip(str(e))
        if model is None:
            model, asset = random_model(mesh, seed=seed), f"synthetic-{mesh}"
        else:
            from swishbench.pipeline.learn.model import load_model

            model, asset = load_model(model), str(model)
        rt = _build(backend, device, dtype, players, model, decay)
        rng = np.random.default_rng(seed)
        pool = [random_rotations(players, rng) for _ in range(8)]
        steps = dict(rt.stage_sequence())
        counter = {"i": 0}
        timer = rt.timer(stage)

        def next_pose():
            counter["i"] += 1
            return pool[counter["i"] % len(pool)]

        if stage in ("upload", "frame"):
            def target():
                rt.set_rotations(next_pose())
                if stage == "frame":
                    rt.frame()
        else:
            if stage not in steps:
                pytest.skip(f"{backend} runtime runs no '{stage}' for this layout")
            target = steps[stage]
        for _ in range(3):  # warm-up: compilation, graph capture, caches
            rt.set_rotations(next_pose())
            target()
        rt.synchronize()

        def setup():  # untimed: fresh poses for stage rounds, and the device queue held busy
            if stage not in ("upload", "frame"):
                rt.set_rotations(next_pose())
            if timer.kind == "events":
                timer.hold(HOLD_S)
            else:
                rt.synchronize()

        benchmark._timer = RuntimeClock(timer)
        benchmark.pedantic(target, setup=setup, rounds=rounds or (50 if players <= 1024 else 10), warmup_rounds=1)
        counts = {"inference": players, "upload": players, "frame": players}
        n = counts.get(stage, rt.layout.count(stage) if stage in rt.layout.stages else players)
        median_s = float(benchmark.stats.stats.median) if benchmark.stats else float("nan")
        benchmark.extra_info.update({
            "column": f"{backend}:{device}", "stage": stage, "players": int(n), "device": device, "dtype": dtype,
            "asset": asset, "timer": "cuda-events" if timer.kind == "events" else "wall", "thread_env": thread_env,
            "per_player_us": 1e6 * median_s / n,
            "allocations_bytes": int(rt.allocations.total_bytes),
            "allocations": [{"name": a.name, "total_bytes": a.total_bytes} for a in rt.allocations.entries],
            **_accuracy(rt, model, stage, pool[counter["i"] % len(pool)]),
        })
        return benchmark.extra_info

    return run


class _StageWithBenchmark:
    """``swishbench_stage`` where pytest-benchmark is active. It names ``benchmark`` in its
    signature, so a test using it has ``benchmark`` among its fixture names at collection:
    pytest-benchmark counts it as a benchmark (``--benchmark-only`` runs it,
    ``--benchmark-skip`` skips it before any runtime is built)."""

    @pytest.fixture
    def swishbench_stage(self, benchmark):
        """A callable that benchmarks one swishbench stage (see swishbench.testing.pytest_plugin)."""
        return _stage_runner(benchmark)


class _StageWithoutBenchmark:
    """``swishbench_stage`` where pytest-benchmark is not installed (or is disabled with
    ``-p no:benchmark``): a test using it skips and says why."""

    @pytest.fixture
    def swishbench_stage(self):
        """Skips: pytest-benchmark is not installed (see swishbench.testing.pytest_plugin)."""
        pytest.skip("pytest-benchmark is not installed (pip install pytest-benchmark)")


def pytest_configure(config):
    """Register the ``swishbench_stage`` fixture that fits this run: one that depends on
    pytest-benchmark's ``benchmark`` when its plugin is registered, else the skipping one."""
    bench = sys.modules.get("pytest_benchmark.plugin")
    active = bench is not None and config.pluginmanager.is_registered(bench)
    config.pluginmanager.register(_StageWithBenchmark() if active else _StageWithoutBenchmark(), "swishbench-stage")


def installed_backends(device: str = "cpu") -> list[str]:
    """Backends that can run here on ``device`` (for parametrising a suite)."""
    from swishbench.backends.registry import list_backends

    return [b.name for b in list_backends() if b.available and device in b.devices and "inference" in b.stages]
