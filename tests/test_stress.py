"""The stability map on every CPU backend and dtype (a real tiny bake and model): every
cell finite or refused as defined, the per-dtype bounds at ordinary poses, agreement
with the float64 reference at the discontinuities, and the fixes found by the map."""

import numpy as np
import pytest

from swishbench.backends.base import buffer_dtype, filter_resolves
from swishbench.backends.precision import activation_bound, layer_bounds
from swishbench.errors import NumericRangeError
from swishbench.harness import stress
from swishbench.kernels import numpy_runtime as ref
from swishbench.testing import random_model, random_rotations


@pytest.fixture(scope="module")
def tiny_target(tiny_bake, tmp_path_factory):
    from swishbench.pipeline.bake.bakefile import open_bake
    from swishbench.pipeline.learn.evaluate import load_eval_set
    from swishbench.pipeline.learn.model import load_model
    from swishbench.pipeline.learn.train import train_asset

    cfg, bake = tiny_bake
    out = tmp_path_factory.mktemp("stress_model")
    import shutil

    shutil.copy(bake, out / bake.name)
    report = train_asset(cfg, "default_body", out)
    with open_bake(bake) as f:
        limits = f["rig/limits"][()]
    ev = load_eval_set(bake)
    if len(ev["rotations"]) < 4:  # the tiny split has few test poses: stress with the training ones too
        ev = load_eval_set(bake, split=0)
    return load_model(report["model"]), ev, limits


@pytest.fixture(scope="module")
def stress_map(tiny_target):
    model, ev, limits = tiny_target
    return stress.run_stress(model, ev, limits, stress.targets_for(None))


def test_every_cell_is_finite_or_refused_as_defined(stress_map):
    assert len(stress_map["targets"]) >= 4
    bad = stress.disagreements(stress_map)
    assert not bad, [(c["case"], c["target"], c.get("status"), c.get("over_bounds"), c.get("message")) for c in bad]
    for c in stress_map["cells"]:
        if c["case"] == "norm_outside":
            assert c["status"] == "refused" and "norm" in c["message"]  # every backend refuses as the reference
        elif c["status"] == "ok":
            assert c["finite"]


def test_ordinary_poses_stay_within_the_stated_bounds_per_dtype(stress_map):
    ordinary = [c for c in stress_map["cells"] if c.get("ordinary")]
    assert {c["target"].split(":")[2] for c in ordinary} >= {"float64", "float32"}
    for c in ordinary:
        for key, bound in stress.BOUNDS[c["target"].split(":")[2]].items():
            assert c[key] <= bound, (c["case"], c["target"], key, c[key], bound)


def test_backends_agree_with_the_reference_at_the_discontinuities(stress_map):
    """180 deg: the canonical sign is chosen in float64 on the host, so no backend lands on
    the other side (which would move the network's input by 2 pi and its output far)."""
    for c in stress_map["cells"]:
        if c["case"] in ("twist_180", "bend_180", "negative_w"):
            assert c["status"] == "ok" and c["weights_rel"] <= stress.BOUNDS[c["target"].split(":")[2]]["weights_rel"], c


def test_canonical_sign_at_and_near_180_degrees():
    q = np.zeros((3, 4, 4))
    q[..., 0] = 1.0
    q[0, 0] = [0.0, 0.0, -1.0, 0.0]  # 180 deg about -y: the same rotation as about +y
    q[1, 0] = [-1e-9, 0.0, 1.0, 0.0]  # just past 180 deg
    q[2, 0] = [0.0, 0.0, 0.0, 0.0]
    q[2, 0, 3] = -1.0
    v = ref.validate_rotations(q)
    assert np.array_equal(v[0, 0], [0.0, 0.0, 1.0, 0.0]) and v[1, 0, 0] > 0 and v[2, 0, 3] == 1.0
    np.testing.assert_allclose(ref.validate_rotations(-q), v, atol=0)


def test_drama_scales_the_rotation_vector_without_wrapping_and_clamps():
    model = random_model("tiny", seed=8)
    q = random_rotations(16, np.random.default_rng(8), limit_deg=40.0)
    f = ref.features(q, 10.0)  # 10 x up to 40 deg per axis: past 180 deg, where exp/log would wrap around
    np.testing.assert_array_equal(f, 10.0 * ref.features(q))
    wrapped = ref.features(ref.drama(q, 10.0))
    assert np.abs(wrapped - f).max() > 1.0  # the quaternion round trip would jump to the other side
    from swishbench.kernels.numpy_runtime import mlp

    z = (np.clip(f, model.feature_min, model.feature_max) - model.feature_mean) / model.feature_std
    want = mlp(z, model.net_weights, model.net_biases, model.activation) * model.weight_scale
    np.testing.assert_allclose(ref.inference(q, model, 10.0), want, atol=1e-12)


def test_half_textures_widen_where_the_filter_cannot_resolve_a_codebook_step():
    assert filter_resolves("float16", 0.25) and filter_resolves("bfloat16", 0.25)
    assert not filter_resolves("float16", 0.999) and not filter_resolves("bfloat16", 0.9)
    assert buffer_dtype("textures", "float16", 0.999) == "float32" and buffer_dtype("textures", "float16", 0.5) == "float16"
    assert buffer_dtype("positions", "bfloat16") == "float32" and buffer_dtype("offsets", "bfloat16") == "bfloat16"
    assert buffer_dtype("textures", "float32", 0.999) == "float32"


def test_activation_bound_holds_and_a_model_that_could_overflow_float16_is_refused():
    model = random_model("tiny", seed=9)
    rng = np.random.default_rng(9)
    f = rng.uniform(model.feature_min, model.feature_max, size=(5000, 12))
    h = (f - model.feature_mean) / model.feature_std
    for k, ((lo, hi), W, b) in enumerate(zip(layer_bounds(model), model.net_weights, model.net_biases)):
        h = h @ W.T + b
        h = ref.activation(model.activation, h) if k < len(model.net_weights) - 1 else h * model.weight_scale
        assert np.all(h >= lo - 1e-9) and np.all(h <= hi + 1e-9)
    scaled = stress._scaled_model(model, 4.0)
    assert activation_bound(scaled) > 65504
    from swishbench.backends import get_backend

    with pytest.raises(NumericRangeError, match="float16"):
        get_backend("torch").runtime(scaled, "cpu", "float16", 2)
    get_backend("torch").runtime(scaled, "cpu", "float32", 2)  # float32 takes it


def test_the_chunked_check_reads_what_the_whole_one_does(tiny_target, monkeypatch):
    model, ev, limits = tiny_target
    case = next(c for c in stress.CASES if c.name == "players_16384")
    target = stress.Target("numba", "cpu", "float32")
    chunked = stress.run_case(case, target, model, ev, limits)
    monkeypatch.setattr(stress, "CHUNK", 1 << 20)  # one chunk: the whole 16384 players at once
    whole = stress.run_case(case, target, model, ev, limits)
    for key in ("weights_rel", "positions_mm", "normals_deg", "textures_deg", "select_agreement",
                "truth_vertex_rmse_mm", "truth_normal_mean_deg"):
        assert chunked[key] == pytest.approx(whole[key], rel=1e-12, abs=1e-12), key
