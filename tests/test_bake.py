"""The bake end to end: file contract, penetration, determinism, numba vs numpy, targets."""

import filecmp

import h5py
import numpy as np
import pytest

from conftest import tiny_config
from swishbench.backends import get_backend
from swishbench.errors import BakeFileError, SwishbenchError
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.job import bake_asset
from swishbench.pipeline.bake.bakefile import open_bake
from swishbench.pipeline.bake.colliders import signed_distance
from swishbench.rig import angles_to_quats
from swishbench.pipeline.bake.simulate import (FLAG_PENETRATING, PROTOCOL_CLOCK, concat_results, detail_heights,
                                              run_protocol, targets)

# numba and numpy bakes of the same spec agree per pose to this [m] (see test_solver).
BAKE_TOL_M = 1e-5


def test_file_follows_the_documented_layout(tiny_bake):
    cfg, path = tiny_bake
    with open_bake(path) as f:
        P = f["poses/rotations"].shape[0]
        N, Nsim = f["game/rest"].shape[0], f["sim/rest"].shape[0]
        H, W = cfg.normal_map.height, cfg.normal_map.width
        expected = {
            "poses/rotations": ((P, 4, 4), np.float32), "poses/split": ((P,), np.uint8),
            "sim/positions": ((P, Nsim, 3), np.float32), "sim/residual": ((P,), np.float32),
            "sim/flags": ((P,), np.uint8), "game/rest": ((N, 3), np.float32),
            "game/faces": ((f["game/faces"].shape[0], 3), np.int32), "game/uv": ((N, 2), np.float32),
            "game/offsets": ((P, N, 3), np.float32), "normals/maps": ((P, H, W, 2), np.float16),
        }
        for name, (shape, dtype) in expected.items():
            assert f[name].shape == shape and f[name].dtype == dtype, name
        assert f["sim/positions"].compression is None and f["sim/positions"].chunks is not None  # docs/reference/bake-file.md: uncompressed
        assert f["sim/positions"].attrs["unit"].startswith("m")
        for key in ("units", "config_json", "asset_hash", "swishbench_version", "solver_json", "format_version"):
            assert key in f.attrs, key
        q = f["poses/rotations"][()]
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
        np.testing.assert_allclose(q, angles_to_quats(f["poses/angles"][()].astype(np.float64)), atol=1e-6)
        split = f["poses/split"][()]
        assert set(np.unique(split)) == {0, 1}
        maps = f["normals/maps"][()].astype(np.float32)
        assert np.isfinite(maps).all() and np.abs(maps).max() <= 1.0 and np.abs(maps).max() > 0
        # Every in-game vertex is a sim vertex.
        np.testing.assert_array_equal(f["sim/rest"][()][f["game/sim_index"][()]], f["game/rest"][()])


def test_no_vertex_inside_a_collider(tmp_path):
    """Sim and in-game vertices of every pose keep out of the colliders (boxes included)."""
    for asset in ("default_backplate", "heavy_body"):
        cfg = tiny_config(bake={"assets": [asset]})
        path = bake_asset(cfg, asset, tmp_path).path
        setup = AssetSetup.build(cfg, asset)
        with open_bake(path) as f:
            x = f["sim/positions"][()].astype(np.float64)
            angles = f["poses/angles"][()].astype(np.float64)
            flags = f["sim/flags"][()]
        R, t = setup.transforms(angles)
        sd = signed_distance(x, setup.colliders, setup.collider_rig.pose(R, t))
        depth = cfg.solver.thickness - sd
        tol = cfg.protocol.penetration_tolerance
        assert depth.max() <= tol, f"{asset}: a vertex is {1e3 * depth.max():.2f} mm inside the thickness shell"
        assert not (flags & FLAG_PENETRATING).any()


def test_same_seed_same_bytes_and_batch_invariance(tiny_bake, tmp_path):
    cfg, path = tiny_bake
    report = bake_asset(tiny_config(), "default_body", tmp_path / "again")
    again = report.path
    assert filecmp.cmp(path, again, shallow=False)
    # The report splits the solver's time (the table's kinematics and frames rows).
    assert set(report.solver_split) == set(PROTOCOL_CLOCK)
    assert report.solver_split["kinematics_s"] > 0 and report.solver_split["steps_s"] > 0
    waited = sum(report.solver_split[k] for k in ("kinematics_wait_s", "steps_s", "state_s"))
    assert 0.5 * report.solver_s < waited <= report.solver_s
    other_batch = bake_asset(tiny_config(bake={"batch": 3}), "default_body", tmp_path / "b3").path
    assert filecmp.cmp(path, other_batch, shallow=False), "a pose's result depends on its batch"


@pytest.fixture(scope="module")
def numpy_reference_bake(tmp_path_factory):
    return bake_asset(tiny_config(bake={"backend": "numpy"}), "default_body", tmp_path_factory.mktemp("ref")).path


@pytest.mark.parametrize("backend", ["numba", "torch", "warp"])
def test_bake_matches_numpy_reference(backend, numpy_reference_bake, tmp_path):
    from swishbench.backends.registry import probe

    if not probe(backend).available:
        pytest.skip(f"{backend} unavailable: {probe(backend).reason}")
    path = bake_asset(tiny_config(bake={"backend": backend}), "default_body", tmp_path).path
    with open_bake(path) as fa, open_bake(numpy_reference_bake) as fb:
        assert fb.attrs["backend"] == "numpy:cpu" and fa.attrs["backend"] == f"{backend}:cpu"
        a, b = fa["sim/positions"][()], fb["sim/positions"][()]
        per_pose = np.abs(a.astype(np.float64) - b).max(axis=(1, 2))
        assert (per_pose <= BAKE_TOL_M).all(), per_pose
        np.testing.assert_allclose(fa["game/offsets"][()], fb["game/offsets"][()], atol=BAKE_TOL_M)
        np.testing.assert_array_equal(fa["sim/flags"][()], fb["sim/flags"][()])


def test_neutral_pose_offsets_are_only_the_rest_sag():
    cfg = tiny_config(protocol={"settle_frames": 40})
    setup = AssetSetup.build(cfg, "default_body")
    solver = get_backend("numba").cloth_solver(setup.model)
    neutral = np.zeros((1, 4, 2))
    x, v = run_protocol(setup, solver, neutral)
    off = targets(setup, neutral, x, v, "numpy").offsets[0]
    top = setup.game.rest[:, 1] >= setup.game.rest[:, 1].max() - 1e-9
    assert np.abs(off[top]).max() < 1e-6  # attached ring does not move
    assert np.abs(off).max() < 0.01  # [m]: sag only
    assert off[:, 1].mean() < 0.0  # the sag is downward
    # A twisted pose moves the cloth much more than the sag: offsets are pose-dependent.
    twisted = np.zeros((1, 4, 2))
    twisted[0, :, 0] = np.radians(10.0)
    x2, v2 = run_protocol(setup, solver, twisted)
    assert np.abs(targets(setup, twisted, x2, v2, "numpy").offsets[0] - off).max() > 2 * np.abs(off).max()


def test_detail_heights_recover_a_known_displacement():
    """Displacing the non-in-game sim particles along the surface normal by h gives height h."""
    setup = AssetSetup.build(tiny_config(), "default_body")
    sim = setup.sim
    rng = np.random.default_rng(5)
    h = rng.uniform(-2e-3, 2e-3, size=len(sim.rest))
    h[sim.game_to_sim] = 0.0
    game = sim.rest[sim.game_to_sim][None]
    from swishbench.pipeline.bake.garment import vertex_normals

    n_game = vertex_normals(game, setup.game.faces, weld=sim.game_to_sim)[0]
    n_fine = sim.fine_from_game @ n_game
    n_fine /= np.linalg.norm(n_fine, axis=1, keepdims=True)
    x = sim.rest.copy()
    x[sim.fine_to_sim] += h[sim.fine_to_sim, None] * n_fine
    got = detail_heights(setup, x[None], game)[0]
    np.testing.assert_allclose(got, h[sim.fine_to_sim], atol=1e-12)


def test_truncated_or_foreign_files_fail_clearly(tiny_bake, tmp_path):
    _, path = tiny_bake
    cut = tmp_path / "cut.h5"
    cut.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(BakeFileError, match="truncated or corrupt"):
        open_bake(cut)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "swishbench.bake"
        f.attrs["format_version"] = 99
    with pytest.raises(BakeFileError, match="version 99"):
        open_bake(other)


@pytest.mark.parametrize("backend", ["warp", "torch", "numba", "numba-lanes"])
def test_a_protocol_kept_on_the_solver_writes_the_per_frame_bits(backend):
    """run_protocol simulates through begin/step/end (warp and torch keep x, v on their device between
    frames, numba's lanes in their layout): the same bits as a frame() per frame, which copies x, v
    both ways every frame; and the velocity is the last frame's displacement."""
    pytest.importorskip(backend.split("-")[0])
    from swishbench.backends.base import ClothSolver

    setup = AssetSetup.build(tiny_config(protocol={"transition_frames": 4, "settle_frames": 3}), "default_body")
    angles = np.radians(np.random.default_rng(3).uniform(-10, 10, size=(3, 4, 2)))

    class PerFrame(ClothSolver):  # the base class's begin/step/end: frame() on the host arrays
        def __init__(self, inner):
            super().__init__(inner.model)
            self.inner = inner

        def frame(self, x, v, kinematics, damping):
            self.inner.frame(x, v, kinematics, damping)

    def solver_of(model):
        if backend == "numba-lanes":
            from swishbench.backends.numba_backend import NumbaClothSolver
            return NumbaClothSolver(model, kernel="lanes")
        return get_backend(backend).cloth_solver(model)

    solver = solver_of(setup.model)
    clock = {}
    x, v = run_protocol(setup, solver, angles, clock=clock)
    assert all(clock[k] >= 0 for k in PROTOCOL_CLOCK) and clock["steps_s"] > 0
    x_ref, v_ref = run_protocol(setup, PerFrame(solver_of(setup.model)), angles)
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(v, v_ref)
    assert np.abs(v).max() > 0 and np.isfinite(x).all()


def _scattered_sim_vertices(asset, n_poses, seed=None):
    """(config, setup, posed colliders, points): every sim vertex of ``asset`` skinned to
    ``n_poses`` sampled poses, then scattered 2 cm (inside and outside the colliders)."""
    from swishbench.pipeline.bake.poses import sample_poses
    from swishbench.rig import skin

    cfg = tiny_config(bake={"assets": [asset]})
    setup = AssetSetup.build(cfg, asset)
    angles = sample_poses(cfg.poses, setup.limits).angles[:n_poses]
    R, t = setup.transforms(angles)
    rng = np.random.default_rng(seed)
    points = skin(setup.sim.rest, setup.sim_weights, R, t) + rng.normal(0.0, 0.02, (len(angles), len(setup.sim.rest), 3))
    return cfg, setup, setup.collider_rig.pose(R, t), points


@pytest.mark.parametrize("asset", ["default_body", "default_backplate", "default_flak"])
def test_compiled_push_out_is_numpy_bit_for_bit(asset):
    """The kinematics' push-out (numba where installed) moves points exactly as numpy does:
    every sim vertex skinned to random poses, many inside capsules and boxes."""
    pytest.importorskip("numba")
    from swishbench.pipeline.bake.colliders import push_out, push_out_numpy

    cfg, setup, posed, points = _scattered_sim_vertices(asset, 7, seed=3)
    want, got = points.copy(), np.full_like(points, np.nan)
    got[...] = points
    push_out_numpy(want, setup.colliders, posed, cfg.solver.thickness)
    push_out(got, setup.colliders, posed, cfg.solver.thickness)
    moved = (want != points).any(-1)
    assert moved.sum() > 100, "the case must push points out"
    np.testing.assert_array_equal(got, want)
    if len(setup.colliders.box_half):
        inside_box = signed_distance(points, setup.colliders, posed) < 0
        assert inside_box.any()


@pytest.mark.parametrize("asset", ["default_body", "default_backplate", "default_flak"])
def test_compiled_signed_distance_is_numpy_bit_for_bit(asset):
    """The targets' signed distance (numba where installed) is numpy's, bit for bit: sim
    vertices skinned to random poses and scattered 2 cm, inside and outside capsules and boxes."""
    pytest.importorskip("numba")
    from swishbench import kernels
    from swishbench.pipeline.bake.colliders import signed_distance_numpy

    assert kernels.compiled("numba_xpbd") is not None  # else this compares numpy with numpy
    seed = np.random.SeedSequence().entropy
    _, setup, posed, points = _scattered_sim_vertices(asset, 5, seed)
    points[1, 7] = np.nan  # a NaN point stays NaN, as np.minimum keeps it
    want = signed_distance_numpy(points, setup.colliders, posed)
    got = signed_distance(points, setup.colliders, posed)
    assert (want < 0).mean() > 0.05 and (want > 0).mean() > 0.05, "the case must have points on both sides"
    assert np.isnan(want[1, 7]) and np.isnan(want).sum() == 1
    np.testing.assert_array_equal(got, want, err_msg=f"seed {seed}")
    if len(setup.colliders.box_half):  # the boxes decide some points' distance
        import dataclasses

        from swishbench.pipeline.bake.colliders import PosedColliders

        rest = dataclasses.replace(setup.colliders, box_centers=setup.colliders.box_centers[:0],
                                   box_half=setup.colliders.box_half[:0])
        caps_only = signed_distance_numpy(points, rest, PosedColliders(posed.capsules, posed.box_centers[:, :0],
                                                                       posed.box_rot[:, :0]))
        assert (caps_only != want).mean() > 0.01


# A float32 bake's rounding, amplified by contacts over the protocol's frames: 8.6 um seen
# on the tiny asset (Warp CPU); the bound is 0.1 mm per pose.
FLOAT32_BAKE_TOL_M = 1e-4


def test_a_float32_bake_is_its_own_identity_and_near_the_reference(numpy_reference_bake, tmp_path):
    from swishbench.backends.registry import probe
    from swishbench.config import asset_identity

    single, double = tiny_config(bake={"backend": "warp", "precision": "float32"}), tiny_config(bake={"backend": "warp"})
    assert asset_identity(single, "default_body")[0] != asset_identity(double, "default_body")[0]
    assert double.bake.solver_label == "warp:cpu" and single.bake.solver_label == "warp:cpu:float32"
    with pytest.raises(SwishbenchError, match=r"bake.precision = 'float32': the numba cloth solver offers float64"):
        bake_asset(tiny_config(bake={"precision": "float32"}), "default_body", tmp_path / "numba")
    if not probe("warp").available:
        pytest.skip(f"warp unavailable: {probe('warp').reason}")
    path = bake_asset(single, "default_body", tmp_path / "warp32").path
    with open_bake(path) as fa, open_bake(numpy_reference_bake) as fb:
        assert fa.attrs["backend"] == "warp:cpu:float32"
        clean = (fa["sim/flags"][()] == 0) & (fb["sim/flags"][()] == 0)
        a, b = fa["sim/positions"][()][clean], fb["sim/positions"][()][clean]
        per_pose = np.abs(a.astype(np.float64) - b).max(axis=(1, 2))
        assert clean.mean() > 0.9 and (per_pose <= FLOAT32_BAKE_TOL_M).all(), per_pose
        assert per_pose.max() > 0.0  # float32 rounding, not the float64 kernels


def test_a_failed_shard_write_stops_the_bake_and_the_resume_completes_it(tiny_bake, tmp_path, monkeypatch):
    """The local executor commits on a thread behind the solver: a commit's error reaches
    the caller (no hang, no lost batch), and the shards before it are kept for --resume."""
    from swishbench.pipeline.bake import bakefile

    cfg, path = tiny_bake
    write = bakefile.write_shard
    calls = []

    def failing(parts, index, result):
        calls.append(index)
        if index == 2:
            raise OSError(28, "No space left on device")
        write(parts, index, result)

    monkeypatch.setattr(bakefile, "write_shard", failing)
    out = tmp_path / "full_disk"
    with pytest.raises(OSError, match="No space left"):
        bake_asset(cfg, "default_body", out)
    parts = out / "default_body.h5.parts"
    assert sorted(p.name for p in parts.glob("batch_*.h5")) == ["batch_000000.h5", "batch_000001.h5"]
    assert not (out / "default_body.h5").exists() and not (out / "default_body.h5.tmp").exists()
    monkeypatch.setattr(bakefile, "write_shard", write)
    report = bake_asset(cfg, "default_body", out, resume=True)
    assert report.baked_poses < report.poses  # only the missing batches
    assert filecmp.cmp(report.path, path, shallow=False)
    assert report.commit_wait_s is not None and report.commit_wait_s >= 0.0


@pytest.mark.parametrize("batch", [3, 5])
def test_the_file_written_batch_by_batch_is_the_one_assembled_from_the_shards(tmp_path, monkeypatch, batch):
    """The local executor writes the final file as batches commit; without that (the Dask
    executor, a resume whose batches were all in) it is assembled from the shards after the
    last batch: the same bytes, for batches that do not divide the files' 16-pose chunks."""
    from swishbench.pipeline.bake.job import BakeJob

    cfg = tiny_config(bake={"batch": batch}, poses={"sobol": 32})
    incremental = bake_asset(cfg, "default_body", tmp_path / "incremental").path
    monkeypatch.setattr(BakeJob, "open_assembly", lambda self: None)
    from_shards = bake_asset(cfg, "default_body", tmp_path / "shards").path
    with open_bake(incremental) as f:
        assert len(f["poses/split"]) > 16  # more than one chunk of rows
    assert filecmp.cmp(incremental, from_shards, shallow=False)


@pytest.mark.parametrize("fft", ["numpy", "pyfftw"])
def test_targets_do_not_depend_on_how_a_batch_is_split_into_tasks(fft):
    """The bake's target tasks (submit_targets: job.TARGET_CHUNK poses each, one FFT thread,
    on a pool) give the bytes of the whole batch in one call, whatever the split: the chunk
    size is a speed knob only."""
    if fft == "pyfftw":
        pytest.importorskip("pyfftw")
    from concurrent.futures import ThreadPoolExecutor

    from swishbench.pipeline.bake import job
    from swishbench.pipeline.bake.poses import sample_poses

    cfg = tiny_config(normal_map={"fft": fft})
    setup = AssetSetup.build(cfg, "default_body")
    seed = np.random.SeedSequence().entropy  # fresh states, the seed in any failure
    rng = np.random.default_rng(seed)
    batch = 2 * job.TARGET_CHUNK + 3  # a ragged last task
    angles = sample_poses(cfg.poses, setup.limits).angles[:batch]
    assert len(angles) == batch
    x = setup.sim.rest[None] + rng.normal(0.0, 2e-3, (batch,) + setup.sim.rest.shape)
    v = rng.normal(0.0, 1e-2, x.shape)
    whole = targets(setup, angles, x, v, fft)  # every core's FFT threads, one call
    with ThreadPoolExecutor(max_workers=3) as pool:
        pooled, _ = job.gather_targets(job.submit_targets(pool, setup, angles, x, v))
    splits = {"pool": pooled}
    for chunk in (1, batch - 1):
        parts = [targets(setup, angles[a:a + chunk], x[a:a + chunk], v[a:a + chunk], fft, 1)
                 for a in range(0, batch, chunk)]
        splits[f"{chunk} poses a task"] = concat_results(parts)
    for label, got in splits.items():
        for name in ("offsets", "maps", "residual", "penetration", "flags", "positions", "rotations"):
            np.testing.assert_array_equal(getattr(got, name), getattr(whole, name), err_msg=f"{name}, {label}, {seed}")
    assert np.isfinite(whole.maps).all() and np.abs(whole.maps).max() > 1e-3  # not a flat map


def test_the_solver_loads_on_its_own_thread_during_setup_and_its_error_reaches_the_bake(tmp_path, monkeypatch):
    """The local executor starts the backend's prepare_cloth_solver before the asset's setup, on
    another thread; a failure there is the bake's error; a cached bake does not load a solver."""
    import threading

    from swishbench.backends.numba_backend import NumbaBackend
    from swishbench.pipeline.bake import job as bake_job

    seen, entered = [], threading.Event()
    build = AssetSetup.build.__func__

    def recording_build(cls, cfg, asset):  # the setup records whether the load had begun
        seen.append(("setup", threading.current_thread().name, entered.wait(timeout=5)))
        return build(cls, cfg, asset)

    def prepare(self, device, precision):
        entered.set()
        seen.append(("prepare", threading.current_thread().name, device, precision))
        raise SwishbenchError("no such device (prepare_cloth_solver)")

    monkeypatch.setattr(bake_job.AssetSetup, "build", classmethod(recording_build))
    monkeypatch.setattr(NumbaBackend, "prepare_cloth_solver", prepare)
    cfg = tiny_config()
    with pytest.raises(SwishbenchError, match=r"no such device \(prepare_cloth_solver\)"):
        bake_asset(cfg, "default_body", tmp_path)
    prepared = [s for s in seen if s[0] == "prepare"]
    assert len(prepared) == 1 and prepared[0][1].startswith("solver-load") and prepared[0][2:] == ("cpu", "float64")
    setup = [s for s in seen if s[0] == "setup"]
    assert setup == [("setup", threading.current_thread().name, True)]  # the load began before the setup

    monkeypatch.undo()
    bake_asset(cfg, "default_body", tmp_path, force=True)
    executor = bake_job.LocalExecutor()
    assert bake_asset(cfg, "default_body", tmp_path, executor=executor).cached
    assert executor._solver_loaded == {}  # a complete file: no load started
