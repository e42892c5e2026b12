"""The timing loop: warm-up apart, calibrated repetitions, device-synchronised samples.

Everything that reads a clock takes it as an argument, so the loop is tested with a fake
clock (tests/test_timing.py): warm-up calls never reach the statistics, the repetition
count follows the calibration, and the statistics are the textbook ones.

One *sample* of a step is ``inner`` back-to-back calls between the two marks of the
runtime's timer (CUDA events on a GPU, ``perf_counter`` after a device synchronise on a
CPU), divided by ``inner``; ``inner`` is calibrated so that a sample lasts at least the
timer's ``min_sample_s`` (the event timers' own cost, several microseconds, is then
amortised instead of being added to every sample). Around the same calls:

- **thread** time, ``time.thread_time`` of the calling thread from just before the start
  mark to just after the end mark. On a CPU runtime this is the work the calling thread
  did; on a GPU runtime the end mark only records an event, so it is the cost of *issuing*
  the step (the paper's "thread time", Swish's dispatch cost), never the wait.
- **process** CPU time, ``time.process_time`` over the same span: every thread of the
  process (numba's and torch's pools), i.e. what the step costs the machine's cores.

On a device with a queue (GPU), the sample is taken with the queue full: before the
start mark the timer enqueues a device busy-wait (``hold``) longer than the host takes to
issue the sample's launches, so the start event fires while the device is busy and the
sample measures the device's own time (launch gaps inside a graph included, host launch
latency excluded). The host-bound **latency** is measured apart (:func:`latency_step`):
from an idle device, host wall time from the call to the synchronised end. A **cold**
sample rewrites a buffer larger than the device's last-level cache first (``flush``, as
triton's ``do_bench`` does), one call per sample.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

KINDS = ("device", "thread", "process", "latency", "cold")
HOLD_MARGIN_S = 20e-6  # device busy-wait beyond the measured issue time of a sample
MAX_INNER = 1000


@dataclass
class Samples:
    """Seconds per call of one step, one list per kind (see the module docstring).

    ``device``: the runtime timer's time (events on GPU, wall on CPU), warm caches;
    ``thread`` / ``process``: CPU time of the calling thread / the whole process over the
    same calls; ``latency``: host wall time from an idle device to the synchronised end
    (GPU runtimes only); ``cold``: device time after a cache flush.
    """

    device_s: list[float] = field(default_factory=list)
    thread_s: list[float] = field(default_factory=list)
    process_s: list[float] = field(default_factory=list)
    latency_s: list[float] = field(default_factory=list)
    cold_s: list[float] = field(default_factory=list)

    def extend(self, other: "Samples") -> None:
        for kind in KINDS:
            getattr(self, f"{kind}_s").extend(getattr(other, f"{kind}_s"))

    def of(self, kind: str) -> list[float]:
        return getattr(self, f"{kind}_s")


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


def inner_calls(estimate_s: float, min_sample_s: float) -> int:
    """Back-to-back calls per sample so that one sample lasts at least ``min_sample_s``."""
    if min_sample_s <= 0.0:
        return 1
    if not math.isfinite(estimate_s) or estimate_s <= 0.0:
        return MAX_INNER
    return int(min(MAX_INNER, max(1, math.ceil(min_sample_s / estimate_s))))


def hold_seconds(issue_estimate_s: float, inner: int) -> float:
    """Device busy-wait before a sample: longer than the host needs to issue ``inner`` calls."""
    return 1.5 * max(issue_estimate_s, 0.0) * inner + HOLD_MARGIN_S


def time_step(run: Callable[[], None], timer, reps: int, before: Callable[[int], None] | None = None,
              inner: int = 1, hold_s: float = 0.0, cold: bool = False,
              thread_clock: Callable[[], float] = time.thread_time,
              process_clock: Callable[[], float] = time.process_time) -> Samples:
    """``reps`` samples of ``inner`` calls of ``run()``; ``before(r)`` runs untimed before
    each sample (input poses rotate). ``hold_s``: device busy-wait queued before each
    sample (GPU timers); ``cold``: flush the caches before each sample (then ``inner`` is 1
    and the samples go to ``cold_s``)."""
    out = Samples()
    if cold:
        inner = 1
    for r in range(reps):
        if before is not None:
            before(r)
        if cold:
            timer.flush()
        if hold_s > 0.0:
            timer.hold(hold_s)
        c0, p0 = thread_clock(), process_clock()
        timer.start()
        for _ in range(inner):
            run()
        timer.end()
        c1, p1 = thread_clock(), process_clock()
        (out.cold_s if cold else out.device_s).append(timer.elapsed() / inner)
        if not cold:
            out.thread_s.append((c1 - c0) / inner)
            out.process_s.append((p1 - p0) / inner)
    return out


def latency_step(run: Callable[[], None], synchronize: Callable[[], None], reps: int,
                 before: Callable[[int], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> Samples:
    """``reps`` host wall-clock samples of one call from an idle device to its synchronised end."""
    out = Samples()
    for r in range(reps):
        if before is not None:
            before(r)
        synchronize()
        t0 = clock()
        run()
        synchronize()
        out.latency_s.append(clock() - t0)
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


def timer_overhead(timer, reps: int = 200, inner: int = 1) -> dict:
    """The timer's own cost per call when a sample is ``inner`` calls: samples of an empty step."""
    return summarize(time_step(lambda: None, timer, reps, inner=inner).device_s)
