"""Example swishbench backend: numba's runtime with its deform stage overridden."""

from __future__ import annotations

import math
import time

from swishbench.backends.numba_backend import OPTIONS as NUMBA_OPTIONS
from swishbench.backends.numba_backend import NumbaBackend, NumbaRuntime
from swishbench.errors import SwishbenchError

OPTIONS = {**NUMBA_OPTIONS,
           "deform_sleep_ms": "milliseconds slept after numba's deform, every call (default 0): a planted "
                              "slowdown that leaves the results as numba's"}


class SubclassRuntime(NumbaRuntime):
    """numba's stages; ``deform`` is numba's, then ``deform_sleep_ms`` of sleep.

    ``deform_calls`` counts the override's calls (tests check that every timed path runs it)."""

    OPTIONS = OPTIONS

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        sleep_ms = self.options.get("deform_sleep_ms", 0.0)
        if not (isinstance(sleep_ms, (int, float)) and math.isfinite(sleep_ms) and sleep_ms >= 0.0):
            raise SwishbenchError(f"subclass-example runtime: option deform_sleep_ms must be a number >= 0, "
                                  f"got {sleep_ms!r}")
        self.deform_sleep_s = float(sleep_ms) / 1e3
        self.deform_calls = 0

    def deform(self):
        super().deform()
        self.deform_calls += 1
        if self.deform_sleep_s > 0.0:
            time.sleep(self.deform_sleep_s)


class SubclassBackend(NumbaBackend):
    name = "subclass-example"
    stages = ("inference", "deform", "select", "unpack")  # runtime stages only: not a cloth solver
    notes = "example plugin: numba's runtime, deform overridden (option deform_sleep_ms: a planted slowdown)"
    runtime_class = SubclassRuntime

    @classmethod
    def framework_version(cls) -> str:
        from importlib.metadata import version

        return f"{version('swishbench-subclass-example')} (numba {NumbaBackend.framework_version()})"
