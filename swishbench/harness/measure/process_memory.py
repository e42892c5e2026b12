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
    resets VmHWM, and with it ``ru_maxrss``); False where the OS offers no way."""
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
