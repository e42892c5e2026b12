"""The conformance suite over every installed backend (numpy, numba, torch, warp, the
example plugins: swishbench-example, and swishbench-subclass-example, numba's runtime with
its deform overridden): each runtime stage against the numpy float64 reference."""

import os

import pytest

from swishbench.backends.registry import list_backends
from swishbench.testing import check_stage, conformance_params

AVAILABLE = [b.name for b in list_backends() if b.available]
REQUIRED_IN_CI = ("numpy", "numba", "torch", "warp", "example", "subclass-example")


# SWISHBENCH_DEVICES=cuda runs the suite on the GPU (on a machine that has one).
DEVICES = tuple(os.environ.get("SWISHBENCH_DEVICES", "cpu").split(","))


def params():
    from swishbench.backends import get_backend

    out = []
    for name in AVAILABLE:
        devices = tuple(d for d in DEVICES if d in get_backend(name).devices())
        if devices:
            out += conformance_params(name, devices=devices)
    return out


@pytest.mark.parametrize("case", params())
def test_stage_matches_reference(case):
    check_stage(case)


def test_ci_has_every_backend():
    if not os.environ.get("CI"):
        pytest.skip("only CI promises every backend is installed")
    missing = [b for b in REQUIRED_IN_CI if b not in AVAILABLE]
    assert not missing, f"backends unavailable in CI: {missing}: " + "; ".join(
        f"{b.name}: {b.reason}" for b in list_backends() if not b.available)


def test_the_subclass_plugin_is_in_the_suite():
    """The subclassing plugin's stages are checked like every backend's: its cases are
    collected (every stage, the frame, the partial layouts) whenever it is installed."""
    if "subclass-example" not in AVAILABLE:
        pytest.skip("subclass example plugin not installed (pip install -e plugins/swishbench-subclass-example)")
    mine = [p for p in params() if p.values[0].backend == "subclass-example"]
    cases = [p.values[0] for p in mine]
    assert {c.stage for c in cases} == {"inference", "dynamics", "deform", "select", "unpack", "frame"}
    assert any(c.layout is not None for c in cases)
    # it lists no dynamics stage: those cases are there, skipped with the reason
    dynamic = [p for p in mine if p.values[0].stage == "dynamics" or len(p.values[0].layout or ()) > 2]
    assert dynamic and all(m.name == "skip" and "no dynamics stage" in m.kwargs["reason"] for p in dynamic
                           for m in p.marks)
