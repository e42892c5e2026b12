"""Learning phase: PCA, SwishNet, database, VQ, artifact; checks from the issue."""

import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import tiny_config

from swishbench.config import LearnConfig
from swishbench.kernels import numpy_runtime as rt
from swishbench.pipeline.learn import fit as learn
from swishbench.pipeline.learn.model import ModelFileError, load_model, save_model
from swishbench.pipeline.learn.train import train_asset
from swishbench.rig import angles_to_quats

# Stated bound: SwishNet fits a smooth synthetic target (sines of the joint angles) to a
# relative RMSE below 5 % of the target's spread with 400 samples.
SYNTHETIC_REL_RMSE = 0.05


def random_rotations(rng, n, deg=10.0):
    return angles_to_quats(np.radians(rng.uniform(-deg, deg, size=(n, 4, 2))))


def test_pca_full_rank_reconstructs_exactly_and_basis_is_orthonormal():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 30)) @ rng.normal(size=(30, 30))
    pca = learn.fit_pca(x, 20)
    np.testing.assert_allclose(pca.basis @ pca.basis.T, np.eye(20), atol=1e-12)
    np.testing.assert_allclose(pca.reconstruct(pca.project(x)), x, atol=1e-9 * np.abs(x).max())
    assert pca.explained[-1] == pytest.approx(1.0) and np.all(np.diff(pca.explained) >= -1e-15)
    low = learn.fit_pca(x, 5)
    np.testing.assert_allclose(low.basis, pca.basis[:5], atol=1e-12)
    with pytest.raises(Exception, match="exceeds"):
        learn.fit_pca(x, 21)


def synthetic(rng, n):
    q = random_rotations(rng, n)
    f = rt.features(q)
    y = np.stack([np.sin(3 * f[:, k % 12]) + 0.5 * f[:, (k + 3) % 12] for k in range(6)], 1) * 0.01
    return q, y


def test_mlp_learns_a_smooth_target_and_is_deterministic():
    rng = np.random.default_rng(1)
    q, y = synthetic(rng, 400)
    cfg = LearnConfig(hidden=[64, 64], epochs=400, patience=60, seed=3, batch=64)
    net = learn.train_network(q, y, cfg)
    q_test, y_test = synthetic(rng, 200)
    rel = np.sqrt(np.mean((net.predict(q_test) - y_test) ** 2)) / y_test.std()
    assert rel < SYNTHETIC_REL_RMSE
    again = learn.train_network(q, y, cfg)
    for a, b in zip(net.net_weights + net.net_biases, again.net_weights + again.net_biases):
        np.testing.assert_array_equal(a, b)


def test_drama_factor_one_is_identity_and_scales_rotation_angle():
    rng = np.random.default_rng(2)
    q = random_rotations(rng, 50, 30.0)
    assert rt.drama(q, 1.0) is q
    angle = 2 * np.arccos(np.clip(np.abs(q[..., 0]), 0, 1))
    angle2 = 2 * np.arccos(np.clip(np.abs(rt.drama(q, 1.5)[..., 0]), 0, 1))
    np.testing.assert_allclose(angle2, 1.5 * angle, atol=1e-9)
    np.testing.assert_allclose(rt.drama(q, 0.0), np.broadcast_to([1.0, 0, 0, 0], q.shape), atol=1e-12)
    np.testing.assert_allclose(rt.quat_exp(rt.quat_log(q)), np.where(q[..., :1] < 0, -q, q), atol=1e-12)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    cfg = tiny_config()
    out = tmp_path_factory.mktemp("tiny_model")
    report = train_asset(cfg, "default_body", out)
    return cfg, load_model(report["model"]), report


def test_clamping_holds_at_and_beyond_the_training_range(tiny_model):
    _, model, _ = tiny_model
    rng = np.random.default_rng(4)
    # Poses far past the limits (drama 4x) predict as the feature box's boundary does.
    q = random_rotations(rng, 16, 8.0)
    far = rt.drama(q, 4.0)
    clamped = np.clip(rt.features(far), model.feature_min, model.feature_max)
    out = rt.inference(far, model)
    assert np.isfinite(out).all()
    z = (clamped - model.feature_mean) / model.feature_std
    np.testing.assert_allclose(out, rt.mlp(z, model.net_weights, model.net_biases, model.activation) * model.weight_scale, atol=1e-12)
    # Exactly at the range's corner and beyond it give the same output.
    at = rt.mlp(((model.feature_max - model.feature_mean) / model.feature_std)[None], model.net_weights,
                model.net_biases, model.activation)
    beyond = rt.inference(rt.quat_exp(3.0 * model.feature_max.reshape(4, 3))[None], model) / model.weight_scale
    np.testing.assert_allclose(beyond, at, atol=1e-12)


def test_select_equals_brute_force():
    rng = np.random.default_rng(5)
    keys = rng.normal(size=(128, 32))
    w = rng.normal(size=(93, 32))
    brute = [min(range(128), key=lambda k: float(np.sum((w[p] - keys[k]) ** 2))) for p in range(93)]
    np.testing.assert_array_equal(rt.select(w, keys), brute)
    np.testing.assert_array_equal(rt.select(keys[[7, 3]], keys), [7, 3])


def test_vq_decodes_codebook_vectors_exactly_and_reports_stored_bytes():
    rng = np.random.default_rng(6)
    block = 4
    codebook = rng.integers(0, 256, size=(8, block, block, 2), dtype=np.uint8)
    labels = rng.integers(0, 8, size=(3, 5, 6))
    maps = rt.dequantize(codebook)[labels].transpose(0, 1, 3, 2, 4, 5).reshape(3, 20, 24, 2)
    vq = learn.vq_compress(maps, block, 8, seed=0)
    for m in range(3):
        decoded = rt.decode_map(m, vq.codebook, vq.indices, 20, 24)
        np.testing.assert_array_equal(decoded, maps[m])  # codebook vectors decode exactly
    rep = vq.report
    assert rep["bytes_compressed"] == vq.codebook.nbytes + vq.indices.nbytes == 8 * 32 + 3 * 30
    assert rep["bytes_bc5"] == 3 * 20 * 24 and rep["ratio_vs_bc5"] == pytest.approx(1440 / 346)
    assert rep["mean_angular_error_deg"] == 0.0 and vq.indices.dtype == np.uint8


def test_unpack_temporal_filter(tiny_model):
    _, model, _ = tiny_model
    h, w = model.map_shape
    rng = np.random.default_rng(8)
    prev = rng.uniform(-0.5, 0.5, size=(3, h, w, 2))
    idx = np.array([0, 2, 1]) % len(model.db_keys)
    copy = rt.unpack(idx, model, prev, 0.0)
    for p, k in enumerate(idx):
        np.testing.assert_array_equal(copy[p], rt.decode_map(int(k), model.vq_codebook, model.vq_indices, h, w))
    blend = rt.unpack(idx, model, prev, 0.25)
    np.testing.assert_allclose(blend, 0.75 * copy + 0.25 * prev, atol=1e-15)
    with pytest.raises(ValueError, match="decay"):
        rt.unpack(idx, model, prev, 1.0)


def test_model_round_trips_and_loads_without_torch(tiny_model, tmp_path):
    _, model, report = tiny_model
    path = tmp_path / "copy.model.h5"
    save_model(model, path)
    again = load_model(path)
    for name in ("pca_mean", "pca_basis", "db_keys", "vq_codebook", "vq_indices", "rest", "skin_weights"):
        np.testing.assert_array_equal(getattr(again, name), getattr(model, name))
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from swishbench.pipeline.learn.model import load_model\n"
        "from swishbench.kernels import numpy_runtime as rt\n"
        f"m = load_model({str(path)!r})\n"
        "q = np.zeros((2, 4, 4)); q[..., 0] = 1\n"
        "w = rt.inference(q, m); pos, n = rt.deform(w, q, m)\n"
        "assert np.isfinite(pos).all() and 'torch' not in [k for k, v in sys.modules.items() if v is not None]\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert report["test"]["test_poses"] > 0 and np.isfinite(report["test"]["network"]["rmse_mm"])


def test_wrong_version_or_truncated_model_fails_clearly(tiny_model, tmp_path):
    _, model, _ = tiny_model
    path = tmp_path / "m.h5"
    save_model(model, path)
    cut = tmp_path / "cut.h5"
    cut.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(cut)
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 7
    with pytest.raises(ModelFileError, match="model format version 7"):
        load_model(path)
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 1
        del f["vq/indices"]
    with pytest.raises(ModelFileError, match="incomplete model file"):
        load_model(path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda q: q.__setitem__((2, 1, 0), np.nan), "player 2, joint spine_1: rotation is not finite"),
        (lambda q: q.__setitem__((0, 3, 2), np.inf), "player 0, joint spine_3: rotation is not finite"),
        (lambda q: q.__setitem__((1, 0), [2.0, 0, 0, 0]), "player 1, joint spine_0: quaternion norm 2 is not 1"),
    ],
    ids=["nan", "inf", "non-unit"],
)
def test_bad_rotations_are_rejected_by_name(tiny_model, edit, message):
    from swishbench.errors import PoseError

    _, model, _ = tiny_model
    q = random_rotations(np.random.default_rng(9), 3)
    edit(q)
    with pytest.raises(PoseError, match=message):
        rt.inference(q, model)
    with pytest.raises(PoseError, match=message.replace("player", "player")):
        rt.deform(np.zeros((3, model.components)), q, model)


def test_wrong_shapes_and_slightly_off_norms(tiny_model):
    from swishbench.errors import PoseError

    _, model, _ = tiny_model
    with pytest.raises(PoseError, match=r"shape \(players, 4, 4\)"):
        rt.inference(np.ones((3, 4)), model)
    q = random_rotations(np.random.default_rng(10), 4) * (1 + 5e-4)  # within tolerance: normalised
    np.testing.assert_allclose(rt.inference(q, model), rt.inference(q / (1 + 5e-4), model), atol=1e-12)


@pytest.mark.parametrize("hidden,activation", [([], "elu"), ([8], "elu"), ([8, 6], "tanh"), ([5, 7, 4], "silu")])
def test_an_ensemble_stored_block_diagonally_predicts_its_members_mean(hidden, activation):
    rng = np.random.default_rng(len(hidden))
    widths = [12, *hidden, 3]
    members = [[rng.normal(size=(widths[k + 1], widths[k])) for k in range(len(widths) - 1)] for _ in range(3)]
    biases = [[rng.normal(size=widths[k + 1]) for k in range(len(widths) - 1)] for _ in range(3)]
    x = rng.normal(size=(17, 12))
    w, b = learn.block_diagonal(members, biases)
    assert [a.shape[0] for a in w[:-1]] == [3 * h for h in hidden]
    mean = np.mean([rt.mlp(x, mw, mb, activation) for mw, mb in zip(members, biases)], axis=0)
    np.testing.assert_allclose(rt.mlp(x, w, b, activation), mean, rtol=1e-12, atol=1e-12)


def test_a_per_component_scale_folds_into_the_last_layer():
    rng = np.random.default_rng(4)
    w = [rng.normal(size=(6, 12)), rng.normal(size=(4, 6))]
    b = [rng.normal(size=6), rng.normal(size=4)]
    scale = np.array([0.5, 2.0, 1e-3, 0.25])
    x = rng.normal(size=(9, 12))
    fw, fb, s = learn.fold_output_scale(w, b, scale)
    np.testing.assert_allclose(rt.mlp(x, fw, fb, "elu") * s, rt.mlp(x, w, b, "elu") * scale, rtol=1e-12)
    same_w, same_b, s1 = learn.fold_output_scale(w, b, np.full(4, 0.3))
    assert s1 == 0.3 and all(a is c for a, c in zip(same_w + same_b, w + b))


def test_trajectory_validation_holds_out_whole_trajectories():
    groups = np.repeat(np.arange(30), np.random.default_rng(5).integers(1, 9, 30))
    cfg = LearnConfig(val_split="trajectory", val_fraction=0.2, seed=1)
    val, train = learn.validation_split(len(groups), cfg, groups)
    assert not set(groups[val]) & set(groups[train])
    assert np.array_equal(np.sort(np.concatenate([val, train])), np.arange(len(groups)))
    assert 0.2 * len(groups) <= len(val) < 0.2 * len(groups) + 8
    with pytest.raises(Exception, match="trajectory ids"):
        learn.validation_split(len(groups), cfg, None)
    by_pose, _ = learn.validation_split(len(groups), cfg.model_copy(update={"val_split": "pose"}), groups)
    assert set(groups[by_pose]) & set(groups[np.setdiff1d(np.arange(len(groups)), by_pose)])


@pytest.mark.parametrize("update", [{"ensemble": 2}, {"loss": "standardized"}, {"schedule": "cosine"}])
def test_each_learn_setting_trains_a_network_that_fits(update):
    rng = np.random.default_rng(6)
    q, y = synthetic(rng, 300)
    y = y * np.array([1.0, 10.0, 0.1, 1.0, 3.0, 0.3])  # components of different spread
    cfg = LearnConfig(hidden=[32, 32], epochs=150, patience=40, seed=2, batch=64)
    base, net = learn.train_network(q, y, cfg), learn.train_network(q, y, cfg.model_copy(update=update))
    q_test, y_test = synthetic(rng, 200)
    y_test = y_test * np.array([1.0, 10.0, 0.1, 1.0, 3.0, 0.3])
    pred = net.predict(q_test)
    assert np.isfinite(pred).all()
    assert np.sqrt(np.mean((pred - y_test) ** 2)) / y_test.std() < 0.1
    assert not np.array_equal(pred, base.predict(q_test))  # the setting took effect
    if "ensemble" in update:
        assert net.net_weights[0].shape[0] == 2 * 32
    if "schedule" in update:  # annealed to zero over every epoch: no patience stop
        impatient = cfg.model_copy(update={"patience": 2, "epochs": 60})
        assert learn.train_network(q, y, impatient.model_copy(update=update)).epochs_run == 60
        assert learn.train_network(q, y, impatient).epochs_run < 60
