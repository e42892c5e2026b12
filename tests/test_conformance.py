"""The conformance suite over every installed backend (numpy, numba, torch, warp, the
example plugin): each runtime stage against the numpy float64 reference."""

import pytest

from swishbench.backends.registry import list_backends
from swishbench.testing import check_stage, conformance_params

AVAILABLE = [b.name for b in list_backends() if b.available]
REQUIRED_IN_CI = ("numpy", "numba", "torch", "warp", "example")


def params():
    out = []
    for name in AVAILABLE:
        out += conformance_params(name, devices=("cpu",))
    return out


@pytest.mark.parametrize("case", params())
def test_stage_matches_reference(case):
    check_stage(case)


def test_ci_has_every_backend():
    import os

    if not os.environ.get("CI"):
        pytest.skip("only CI promises every backend is installed")
    missing = [b for b in REQUIRED_IN_CI if b not in AVAILABLE]
    assert not missing, f"backends unavailable in CI: {missing}: " + "; ".join(
        f"{b.name}: {b.reason}" for b in list_backends() if not b.available)
