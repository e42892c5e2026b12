"""The timing loop: warm-up apart, calibrated repetitions, device-synchronised samples.

Everything that reads a clock takes it as an argument, so the loop is tested with a fake
clock (tests/test_timing.py): warm-up calls never reach the statistics, the repetition
count follows the calibration, and the statistics are the textbook ones.

A *sample* is one repetition of a step, timed by the runtime's timer (CUDA events on a
GPU, ``perf_counter`` after a device synchronise on a CPU) and, around the same call, by
the calling thread's CPU clock (``time.thread_time``): the paper's "thread time" of the
CPU side of a stage (its dispatch cost when the work runs on a GPU).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class Samples:
    """Seconds per repetition of one step: device (or wall) time and calling-thread CPU time."""

    device_s: list[float] = field(default_factory=list)
    thread_s: list[float] = field(default_factory=list)

    def extend(self, other: "Samples") -> None:
        self.device_s += other.device_s
        self.thread_s += other.thread_s


def summarize(seconds: list[float]) -> dict:
    """median, IQR (q3 - q1) and p95 in microseconds, linear interpolation (numpy's default)."""
    if not seconds:
        raise ValueError("no samples")
    us = np.asarray(seconds, dtype=np.float64) * 1e6
    q1, med, q3, p95 = np.percentile(us, [25, 50, 75, 95])
    return {"median_us": float(med), "iqr_us": float(q3 - q1), "p95_us": float(p95), "reps": int(len(us))}


def calibrate(estimate_s: float, min_time_s: float, min_reps: int, max_reps: int) -> int:
    """Repetitions so that they fill ``min_time_s`` at ``estimate_s`` each, within [min_reps, max_reps]."""
    if not math.isfinite(estimate_s) or estimate_s <= 0.0:
        return max_reps
    return int(min(max_reps, max(min_reps, math.ceil(min_time_s / estimate_s))))


def time_step(run: Callable[[], None], timer, reps: int, before: Callable[[int], None] | None = None,
              thread_clock: Callable[[], float] = time.thread_time) -> Samples:
    """``reps`` samples of ``run()``; ``before(r)`` runs untimed before each (input poses rotate)."""
    out = Samples()
    for r in range(reps):
        if before is not None:
            before(r)
        c0 = thread_clock()
        timer.start()
        run()
        out.device_s.append(timer.stop())
        out.thread_s.append(thread_clock() - c0)
    return out


def warm_up(run: Callable[[], None], synchronize: Callable[[], None], calls: int,
            clock: Callable[[], float] = time.perf_counter) -> float:
    """Run ``calls`` untimed repetitions (compilation, caches, CUDA-graph capture); their
    wall seconds, reported apart from the stage times."""
    t0 = clock()
    for _ in range(calls):
        run()
    synchronize()
    return clock() - t0


def timer_overhead(timer, reps: int = 200) -> dict:
    """The timer's own cost: samples of an empty step."""
    return summarize(time_step(lambda: None, timer, reps).device_s)


class NullTimer:
    """A timer over an injected clock (tests, and host-only steps)."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter):
        self._clock, self._t0 = clock, 0.0

    def start(self) -> None:
        self._t0 = self._clock()

    def stop(self) -> float:
        return self._clock() - self._t0
