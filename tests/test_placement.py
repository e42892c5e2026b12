"""Mixed placement: inference on one backend, the rest on another, with a measured transfer."""

import numpy as np
import pytest

from swishbench.backends.placement import build_runtime
from swishbench.errors import SwishbenchError
from swishbench.kernels import runtime_numpy as ref
from swishbench.testing import TOLERANCES, random_model, random_rotations


def test_cpu_inference_other_backend_rest_matches_reference():
    model = random_model("tiny", seed=11)
    rng = np.random.default_rng(11)
    q = random_rotations(93, rng)
    placement = {"inference": "numpy:cpu", "deform": "numba:cpu", "select": "numba:cpu", "unpack": "numba:cpu"}
    rt = build_runtime(model, placement, 93, dtype={"numpy:cpu": "float64", "numba:cpu": "float32"}, decay=0.0)
    steps = [name for name, _ in rt.stage_sequence()]
    assert steps == ["inference", "transfer weights numpy:cpu -> numba:cpu", "deform", "select", "unpack"]
    rt.poison()
    rt.set_rotations(q)
    rt.frame()
    w = ref.inference(q, model)
    pos, _ = ref.deform(w, q, model)
    np.testing.assert_allclose(rt.read("weights"), w, atol=1e-12)
    np.testing.assert_allclose(rt.read("positions"), pos, atol=TOLERANCES["float32"]["positions"])
    idx = rt.read("index")
    np.testing.assert_allclose(rt.read("textures"), ref.unpack(idx, model, np.zeros((93, *model.map_shape, 2)), 0.0), atol=1e-6)
    assert any("[numpy:cpu]" in a.name for a in rt.allocations.entries)
    assert any("[numba:cpu]" in a.name for a in rt.allocations.entries)


def test_bad_placement_is_a_clear_error():
    model = random_model("tiny")
    with pytest.raises(SwishbenchError, match="expected 'backend:device'"):
        build_runtime(model, "numba", 4)
    with pytest.raises(SwishbenchError, match="no backend:device for stage"):
        build_runtime(model, {"inference": "numpy:cpu", "deform": "numba:cpu"}, 4)
