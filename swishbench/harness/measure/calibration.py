"""The machine's own speed: a small fixed workload timed in every run, so that a result
compared with a baseline from another day or machine can be normalised by it.

The workload mixes what the runtime stages do on a CPU (a dense float64 matrix product on
one BLAS thread, a memory copy past the caches' small levels, a sort, element-wise
arithmetic), a few milliseconds in all; its median over repetitions is recorded as
``machine.calibration_us``, the repetitions as ``machine.calibration_samples_us``. A ratio of calibrations new / base says how much faster or
slower the machine itself ran; `swishbench compare --normalize` divides by it.
"""

from __future__ import annotations

import time

import numpy as np

REPS = 15


def workload(rng_seed: int = 0):
    rng = np.random.default_rng(rng_seed)
    a = rng.random((192, 192))
    b = rng.random(1 << 18)  # 2 MiB
    c = rng.random(20000)

    def run():
        a @ a
        np.copyto(np.empty_like(b), b)
        np.sort(c)
        np.tanh(b[: 1 << 16] * 1.5 + 0.25)

    return run


def calibration_us(reps: int = REPS) -> float:
    """Median microseconds of the fixed workload (one BLAS thread)."""
    return float(np.median(calibration_samples_us(reps)))


def calibration_samples_us(reps: int = REPS) -> list[float]:
    """The fixed workload's samples [us] (one BLAS thread): a comparison normalised by their
    median carries their spread too."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # the BLAS keeps its own thread count
        import contextlib

        threadpool_limits = lambda **_: contextlib.nullcontext()  # noqa: E731
    run = workload()
    samples = []
    with threadpool_limits(limits=1, user_api="blas"):
        run()
        for _ in range(reps):
            t0 = time.perf_counter()
            run()
            samples.append(time.perf_counter() - t0)
    return [1e6 * v for v in samples]
