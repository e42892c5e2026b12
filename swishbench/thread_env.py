"""The thread pools' environment every measuring process sets before a framework loads.

Backends run interleaved in one process, each with its own thread pool (numba's,
OpenBLAS's under numpy, torch's OpenMP). Threads that spin-wait after a call steal the
cores from the next backend's pool: on 2 cores numba's frame was 40x slower beside torch,
and numpy's deform 7x slower with two OpenBLAS threads than with one. So, unless the user
set them, OpenMP threads sleep when idle and numpy's BLAS runs one thread (the
reference's speed is not the point of a run). A sleeping pool is woken by every parallel
region, at tens of microseconds a region, several per frame: so idle threads spin a short
while before they sleep (GOMP_SPINCOUNT, libgomp: numba's omp layer and torch's CPU ops),
as a game engine's job system does. A frame's stages then run back to back on an awake
pool, and another backend's pool gets the cores back within a millisecond.
"""

from __future__ import annotations

import os

THREAD_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "20000", "OPENBLAS_NUM_THREADS": "1"}


def apply_thread_env() -> dict:
    """Set THREAD_ENV defaults before any framework loads; returns what is in effect."""
    for key, value in THREAD_ENV.items():
        os.environ.setdefault(key, value)
    return {key: os.environ[key] for key in THREAD_ENV}
