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
