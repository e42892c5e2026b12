"""This process's resident memory: its peak, now, and handing freed memory back to the OS."""

from __future__ import annotations

import ctypes
import gc
import os


def rss_peak_bytes() -> int | None:
    """The peak resident set of this process so far (None where the OS does not say)."""
    try:
        import resource
    except ImportError:  # not on Windows
        return None
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # kB on Linux


def reset_peak() -> bool:
    """Start a new peak from the present resident set (Linux: writing 5 to /proc/self/clear_refs
    resets VmHWM, and with it ``ru_maxrss``: a tool reading the process's peak from outside,
    ``/usr/bin/time -v``, then sees only what came after; for tests and probes, not commands);
    False where the OS offers no way."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_since_reset_bytes() -> int | None:
    """VmHWM: the peak resident set since the last :func:`reset_peak` (or since start)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


class PeakSampler:
    """The largest resident set seen while it runs, sampled every ``interval_s`` by a thread
    (``with PeakSampler() as s: ...; s.peak_bytes``). It leaves the process's own peak alone
    (outside tools still read the true one); a spike shorter than the interval, or one while
    a kernel holds the GIL throughout, can be missed: the run's peak is :func:`rss_peak_bytes`."""

    def __init__(self, interval_s: float = 0.005):
        import threading

        self.interval_s = interval_s
        self.peak_bytes = rss_now_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _sample(self):
        now = rss_now_bytes()
        if now is not None and (self.peak_bytes is None or now > self.peak_bytes):
            self.peak_bytes = now

    def _run(self):
        while not self._stop.wait(self.interval_s):
            self._sample()

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._sample()


def rss_now_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return None


def release() -> None:
    """Collect garbage and return the freed heap to the OS (glibc keeps freed blocks of a
    runtime's buffers mapped otherwise, so one large case would set every later one's floor)."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass
