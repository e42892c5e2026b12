"""Mixed placement: inference on one backend, the rest on another, with a measured transfer."""

import numpy as np
import pytest

from swishbench.backends.placement import build_runtime
from swishbench.errors import SwishbenchError
from swishbench.kernels import numpy_runtime as ref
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


def _outputs(rt):
    return {name: rt.read(name) for name in ("positions", "normals", "index", "textures")}


def test_overlapped_frame_is_the_plain_frame_one_frame_late():
    """Swish's overlap: the device frame of pose k-1 runs under the host inference of pose k,
    so frame k's outputs are the plain runtime's frame k-1, bit for bit (same kernels, same
    float32 rotations); the first frame fills the pipeline with its own pose, and the host's
    weights are always the latest pose's."""
    pytest.importorskip("warp")
    model = random_model("tiny", seed=21)
    rng = np.random.default_rng(21)
    poses = [random_rotations(6, rng) for _ in range(4)]
    placement = {"inference": "numba:cpu", "deform": "warp:cpu", "select": "warp:cpu", "unpack": "warp:cpu"}
    plain = build_runtime(model, placement, 6, dtype="float32", decay=0.0)
    lagged = build_runtime(model, placement, 6, dtype="float32", decay=0.0, overlap=True)
    assert [n for n, _ in lagged.stage_sequence()][1] == "transfer rotations+weights numba:cpu -> warp:cpu"
    plain_out, plain_weights = [], []
    for q in poses:
        plain.set_rotations(q)
        plain.frame()
        plain_out.append(_outputs(plain))
        plain_weights.append(plain.read("weights"))
    lagged.poison()
    for k, q in enumerate(poses):
        lagged.set_rotations(q)
        lagged.frame()
        got = _outputs(lagged)
        for name, want in plain_out[max(0, k - 1)].items():
            np.testing.assert_array_equal(got[name], want, err_msg=f"frame {k}: {name}")
        np.testing.assert_array_equal(lagged.read("weights"), plain_weights[k])


def test_overlapped_runtime_run_stage_by_stage_is_the_current_pose():
    """The harness times the steps one by one: inference, then the transfer of its pose and
    weights, then the device stages, all on the pose just set (no lag)."""
    model = random_model("tiny", seed=22)
    q = random_rotations(5, np.random.default_rng(22))
    placement = {"inference": "numba:cpu", "deform": "numpy:cpu", "select": "numpy:cpu", "unpack": "numpy:cpu"}
    rt = build_runtime(model, placement, 5, dtype={"numba:cpu": "float64", "numpy:cpu": "float64"}, overlap=True)
    rt.poison()
    rt.set_rotations(q)
    for _, run in rt.stage_sequence():
        run()
    pos, _ = ref.deform(ref.inference(q, model), q, model)
    np.testing.assert_allclose(rt.read("positions"), pos, atol=1e-9)


def test_overlap_needs_inference_alone_on_a_host_placement():
    model = random_model("tiny")
    with pytest.raises(SwishbenchError, match="overlap: 'numba:cpu' runs every stage"):
        build_runtime(model, "numba:cpu", 4, overlap=True)
    placement = {"inference": "numba:cpu", "deform": "numba:cpu", "select": "numpy:cpu", "unpack": "numpy:cpu"}
    with pytest.raises(SwishbenchError, match="inference must be the only stage on 'numba:cpu'"):
        build_runtime(model, placement, 4, dtype={"numba:cpu": "float32", "numpy:cpu": "float64"}, overlap=True)
