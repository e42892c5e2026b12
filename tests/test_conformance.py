"""The conformance suite over every installed backend (numpy, numba, torch, warp, the
example plugin): each runtime stage against the numpy float64 reference."""

import os

import pytest

from swishbench.backends.registry import list_backends
from swishbench.testing import check_stage, conformance_params

AVAILABLE = [b.name for b in list_backends() if b.available]
REQUIRED_IN_CI = ("numpy", "numba", "torch", "warp", "example")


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
