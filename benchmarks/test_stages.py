"""The swishbench stages under pytest-benchmark, over every installed backend.

    pytest benchmarks --benchmark-json out.json           # then: swishbench compare old.json out.json
    pytest benchmarks --benchmark-compare --benchmark-compare-fail=median:10%

Each case times one stage (or the whole frame with its rotation upload) at 93 players of
a synthetic 1025-vertex model with the runtime's own timer (CUDA events on a GPU), and
records per-player microseconds, the allocations and the accuracy in ``extra_info``
(the ``swishbench_stage`` fixture of swishbench's pytest plugin).
"""

import pytest

from swishbench.testing.pytest_plugin import installed_backends

STAGES = ("inference", "deform", "select", "unpack", "frame")
DEVICES = ["cpu"] + (["cuda"] if installed_backends("cuda") else [])
CASES = [(b, d) for d in DEVICES for b in installed_backends(d)]


def _dtype(backend):
    from swishbench.backends import get_backend

    dtypes = get_backend(backend).dtypes
    return "float32" if "float32" in dtypes else dtypes[0]


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("backend, device", CASES, ids=[f"{b}-{d}" for b, d in CASES])
def test_stage(swishbench_stage, backend, device, stage):
    info = swishbench_stage(stage, backend=backend, device=device, dtype=_dtype(backend), players=93)
    assert info["per_player_us"] > 0
