"""Dynamic ground truth (pipeline/bake/dynamic.py): animations played at the frame rate, the
cloth carrying its state from frame to frame, on the tiny asset with a settle long enough
for a true rest (the tiny config's 6 settle frames leave the cloth still sagging)."""

import numpy as np
import pytest
from conftest import tiny_config

from swishbench.backends import get_backend
from swishbench.errors import SwishbenchError
from swishbench.pipeline.bake import dynamic as dyn
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.simulate import run_protocol, targets

# numba runs the numpy reference's floating-point operations in the same order: the bake's
# per-pose bound (tests/test_bake.py) holds frame by frame.
TRAJECTORY_TOL_M = 1e-5


@pytest.fixture(scope="module")
def setup():
    return AssetSetup.build(tiny_config(protocol={"settle_frames": 60}), "default_body")


def _poses(setup, *fractions):
    lim = setup.limits
    return [lim.low + f * (lim.high - lim.low) for f in fractions]


def _ramp(a, b, frames):
    s = np.linspace(0.0, 1.0, frames)[:, None, None]
    return (a[None] + s * (b - a)[None])[None]


def test_animations_stay_within_the_limits_and_move_at_their_rates(setup):
    slow = dyn.dynamic_animations(setup.limits, 3, 120, 60.0, (0.2, 0.3), np.random.default_rng(0))
    fast = dyn.dynamic_animations(setup.limits, 3, 120, 60.0, (2.0, 3.0), np.random.default_rng(0))
    assert slow.shape == fast.shape == (3, 120, 4, 2)
    setup.limits.check(fast.reshape(-1, 4, 2), source="fast animations")
    ratio = np.abs(np.diff(fast, axis=1)).mean() / np.abs(np.diff(slow, axis=1)).mean()
    assert 4.0 < ratio < 20.0  # 10x the frequency: about 10x the speed (tanh saturation aside)
    with pytest.raises(SwishbenchError, match="hz"):
        dyn.dynamic_animations(setup.limits, 1, 10, 60.0, (2.0, 1.0), np.random.default_rng(0))


def test_a_held_pose_stays_where_the_protocol_settled_it(setup):
    solver = get_backend("numba").cloth_solver(setup.model)
    (b,) = _poses(setup, 0.8)
    x = dyn.run_trajectories(setup, solver, np.repeat(b[None, None], 30, axis=1))
    settled, _ = run_protocol(setup, solver, b[None])
    np.testing.assert_array_equal(x[0, 0], settled[0])  # frame 0 is the bake's own state
    assert np.abs(x[0] - x[0, :1]).max() < 5e-5  # at rest: no frame moves it by 0.05 mm


def test_faster_motion_lags_further_behind_the_quasi_static_state(setup):
    solver = get_backend("numba").cloth_solver(setup.model)
    a, b = _poses(setup, 0.2, 0.8)
    settled, _ = run_protocol(setup, solver, b[None])

    def lag_mm(frames):
        x = dyn.run_trajectories(setup, solver, _ramp(a, b, frames))
        return 1e3 * np.sqrt(np.mean(np.sum((x[0, -1] - settled[0]) ** 2, axis=-1)))

    fast, slow = lag_mm(3), lag_mm(40)
    assert fast > 5.0 * slow and fast > 10.0, (fast, slow)


def test_numba_plays_a_trajectory_as_the_numpy_reference(setup):
    anim = dyn.dynamic_animations(setup.limits, 2, 5, 60.0, (1.0, 2.0), np.random.default_rng(3))
    want = dyn.run_trajectories(setup, get_backend("numpy").cloth_solver(setup.model), anim)
    got = dyn.run_trajectories(setup, get_backend("numba").cloth_solver(setup.model), anim)
    per_frame = np.abs(got - want).max(axis=(2, 3))
    assert np.isfinite(got).all() and (per_frame <= TRAJECTORY_TOL_M).all(), per_frame
    assert np.abs(want[:, -1] - want[:, 0]).max() > 1e-3  # the frames really move


def test_offsets_are_the_bakes_definition_frame_by_frame(setup):
    anim = dyn.dynamic_animations(setup.limits, 2, 3, 60.0, (1.0, 2.0), np.random.default_rng(4))
    x = dyn.run_trajectories(setup, get_backend("numba").cloth_solver(setup.model), anim)
    offsets = dyn.trajectory_offsets(setup, anim, x)
    assert offsets.shape == (2, 3, len(setup.game.rest), 3)
    for f in range(3):
        want = targets(setup, anim[:, f], x[:, f], np.zeros_like(x[:, f]), "numpy").offsets
        np.testing.assert_allclose(offsets[:, f], want, atol=1e-6)  # the bake stores float32


def test_bad_animations_are_refused_by_shape_and_limits(setup):
    solver = get_backend("numba").cloth_solver(setup.model)
    with pytest.raises(SwishbenchError, match=r"\(A, T >= 1, 4, 2\)"):
        dyn.run_trajectories(setup, solver, np.zeros((2, 4, 2)))
    wild = np.full((1, 2, 4, 2), 10.0)  # radians, far outside any joint limit
    with pytest.raises(Exception, match="dynamic animations"):
        dyn.run_trajectories(setup, solver, wild)


# ----------------------------------------------------------------------------- the bake file's /dynamic
def test_the_bake_file_holds_the_dynamic_animations(tmp_path):
    from swishbench.config import asset_identity
    from swishbench.pipeline.bake.bakefile import open_bake
    from swishbench.pipeline.bake.job import bake_asset

    plain = tiny_config(protocol={"settle_frames": 30})
    cfg = tiny_config(protocol={"settle_frames": 30}, dynamics={"animations": 3, "seconds": 0.25, "test_fraction": 0.34})
    with_default = tiny_config(protocol={"settle_frames": 30}, dynamics={"seconds": 9.0})  # animations = 0
    assert asset_identity(with_default, "default_body") == asset_identity(plain, "default_body")
    assert asset_identity(cfg, "default_body")[0] != asset_identity(plain, "default_body")[0]
    path = bake_asset(cfg, "default_body", tmp_path).path
    setup = AssetSetup.build(cfg, "default_body")
    angles, split = dyn.dynamic_poses(cfg, setup.limits)
    with open_bake(path) as f:
        assert f.attrs["format_version"] == 3 and f["dynamic"].attrs["fps"] == cfg.solver.fps
        g = f["dynamic"]
        assert g["angles"].shape == (3, 15, 4, 2) and g["offsets"].shape == (3, 15, len(setup.game.rest), 3)
        np.testing.assert_array_equal(g["split"][()], split)
        assert split.sum() == 1 and (g["flags"][()] == 0).all()
        np.testing.assert_allclose(g["angles"][()], angles, atol=1e-6)
        x = dyn.run_trajectories(setup, get_backend("numba").cloth_solver(setup.model), angles)
        np.testing.assert_allclose(g["offsets"][()], dyn.trajectory_offsets(setup, angles, x), atol=1e-6)
        assert "unit" in g["offsets"].attrs and "poses/rotations" in f  # the per-pose bake is all there too
    plain_path = bake_asset(plain, "default_body", tmp_path / "plain").path
    with open_bake(plain_path) as f:
        assert "dynamic" not in f


def test_a_version_2_file_is_still_read_and_another_is_refused(tiny_bake, tmp_path):
    import shutil

    import h5py

    from swishbench.errors import BakeFileError
    from swishbench.pipeline.bake.bakefile import open_bake

    _, path = tiny_bake
    for version, readable in ((2, True), (3, True), (1, False), (4, False)):
        copy = tmp_path / f"v{version}.h5"
        shutil.copy(path, copy)
        with h5py.File(copy, "a") as f:
            f.attrs["format_version"] = version
        if readable:
            with open_bake(copy) as f:
                assert f["poses/rotations"].shape[0] > 0
        else:
            with pytest.raises(BakeFileError, match=f"format version {version}; this swishbench reads version 2 or 3"):
                open_bake(copy)


def test_an_interrupted_dynamic_bake_resumes_from_its_committed_chunks(tmp_path, monkeypatch):
    from swishbench.pipeline.bake import job as bake_job
    from swishbench.pipeline.bake.bakefile import open_bake

    cfg = tiny_config(protocol={"settle_frames": 30}, dynamics={"animations": 3, "seconds": 0.1},
                      bake={"batch": 2})  # two chunks of animations: 2 + 1
    real = bake_job.bakefile.write_dynamic_shard
    calls = []

    def stop_after_first(parts, index, result):
        real(parts, index, result)
        calls.append(index)
        if index == 0:
            raise KeyboardInterrupt  # killed after the first chunk was committed

    monkeypatch.setattr(bake_job.bakefile, "write_dynamic_shard", stop_after_first)
    with pytest.raises(KeyboardInterrupt):
        bake_job.bake_asset(cfg, "default_body", tmp_path)
    monkeypatch.setattr(bake_job.bakefile, "write_dynamic_shard", lambda *a: (calls.append(a[1]), real(*a)))
    path = bake_job.bake_asset(cfg, "default_body", tmp_path, resume=True).path
    assert calls == [0, 1]  # the second run baked only the missing chunk
    fresh = bake_job.bake_asset(cfg, "default_body", tmp_path / "fresh").path
    with open_bake(path) as a, open_bake(fresh) as b:
        np.testing.assert_array_equal(a["dynamic/offsets"][()], b["dynamic/offsets"][()])


def test_the_dynamic_against_static_benchmark_writes_its_record(tmp_path):
    import json

    import conftest

    module = conftest.benchmark_module("dynamic_vs_static")
    cfg_path = tmp_path / "tiny_long_settle.toml"
    cfg_path.write_text(conftest.TINY.read_text().replace("settle_frames = 6", "settle_frames = 60"))
    out = tmp_path / "record.json"
    record = module.main(["--config", str(cfg_path), "--animations", "2", "--seconds", "0.5", "--hz", "2,3",
                          "--every", "5", "--skip-s", "0.2", "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["schema"] == "swishbench.dynamic_vs_static/1" and written["machine"]["cpu_id"]
    assert written["compared_frames"] == [12, 17, 22, 27] and len(written["per_animation_rms_mm"]) == 2
    assert written["all"]["rms_mm"] == record["all"]["rms_mm"] > 1.0  # 2-3 Hz moves the cloth off its rest
