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


def test_mixed_placement_with_a_partial_layout_allocates_only_what_each_part_runs():
    from swishbench.backends.base import Layout

    model = random_model("tiny", seed=12)
    q = random_rotations(10, np.random.default_rng(12))
    placement = {"inference": "numpy:cpu", "deform": "numba:cpu", "select": "numpy:cpu", "unpack": "numba:cpu"}
    layout = Layout(10, mesh=4, normals=7)  # players 0-3 mesh, 3-9 normal maps (player 3 both)
    rt = build_runtime(model, placement, 10, dtype={"numpy:cpu": "float64", "numba:cpu": "float64"},
                       layout=layout)
    numba = rt.parts["numba:cpu"]
    assert set(numba.buffers) == {"rotations", "weights", "offsets", "positions", "normals", "index", "textures"}
    assert numba.buffers["positions"].shape[0] == 4 and numba.buffers["textures"].shape[0] == 7
    assert set(rt.parts["numpy:cpu"].buffers) == {"rotations", "weights", "index"}
    rt.poison()
    rt.set_rotations(q)
    rt.frame()
    w = ref.inference(q, model)
    pos, _ = ref.deform(w[:4], q[:4], model)
    np.testing.assert_allclose(rt.read("positions"), pos, atol=1e-9)
    np.testing.assert_array_equal(rt.read("index"), ref.select(w[3:], model.db_keys))


def test_mesh_only_layout_drops_the_normal_map_stages():
    from swishbench.backends import get_backend
    from swishbench.backends.base import Layout

    rt = get_backend("numpy").runtime(random_model("tiny"), players=5, layout=Layout(5, 5, 0))
    assert rt.layout.stages == ("inference", "deform")
    assert [name for name, _ in rt.stage_sequence()] == ["inference", "deform"]
    names = {a.name for a in rt.allocations.entries}
    assert not any("Normal" in n for n in names), names
    with pytest.raises(SwishbenchError, match="no buffer 'textures'"):
        rt.read("textures")
    with pytest.raises(SwishbenchError, match="must each be in"):
        Layout(5, 2, 2)
