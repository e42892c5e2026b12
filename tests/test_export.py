"""Tests for swishbench.pipeline.bake.export on a tiny synthetic bake file."""

import h5py
import numpy as np
import pytest
import trimesh
from PIL import Image

from swishbench.errors import BakeFileError, SwishbenchError
from swishbench.pipeline.bake.export import export_bake, normal_map_rgb8

N_AROUND, N_RINGS, N_POSE, H, W = 10, 6, 5, 8, 12


def tube():
    """A tube grid with a duplicated seam column (u = 0 = 1), like garment.tube_mesh."""
    theta = 2 * np.pi * np.arange(N_AROUND + 1) / N_AROUND
    tt, yy = np.meshgrid(theta, np.linspace(0.9, 1.3, N_RINGS))
    rest = np.stack([0.15 * np.sin(tt), yy, 0.12 * np.cos(tt)], -1).reshape(-1, 3)
    uu, vv = np.meshgrid(np.arange(N_AROUND + 1) / N_AROUND, np.linspace(0, 1, N_RINGS))
    uv = np.stack([uu, vv], -1).reshape(-1, 2)
    idx = np.arange(N_RINGS * (N_AROUND + 1)).reshape(N_RINGS, N_AROUND + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    ring, col = np.divmod(np.arange(len(rest)), N_AROUND + 1)
    sim_index = ring * N_AROUND + col % N_AROUND  # the seam column shares the u = 0 particle
    return rest, faces, uv, sim_index


def write_bake(path, fmt="swishbench.bake", version=2):
    rng = np.random.default_rng(7)
    rest, faces, uv, sim_index = tube()
    n, n_sim = len(rest), N_RINGS * N_AROUND
    sim_rest = np.zeros((n_sim, 3))
    sim_rest[sim_index] = rest
    xy = rng.uniform(-0.6, 0.6, (N_POSE, H, W, 2))
    with h5py.File(path, "w") as f:
        f["poses/rotations"] = rng.normal(size=(N_POSE, 4, 4)).astype(np.float32)
        f["poses/angles"] = rng.uniform(-0.5, 0.5, (N_POSE, 4, 2)).astype(np.float32)
        f["poses/split"] = np.array([0, 0, 1, 0, 1], np.uint8)
        f["poses/source"] = np.ones(N_POSE, np.uint8)
        f["poses/trajectory"] = np.arange(N_POSE, dtype=np.int32)
        f["poses/frame"] = np.zeros(N_POSE, np.int32)
        f["sim/positions"] = (sim_rest + rng.normal(0, 0.01, (N_POSE, n_sim, 3))).astype(np.float32)
        f["sim/residual"] = rng.uniform(1e-4, 1e-2, N_POSE).astype(np.float32)
        f["sim/penetration"] = np.zeros(N_POSE, np.float32)
        f["sim/flags"] = np.array([0, 1, 0, 2, 0], np.uint8)
        f["sim/rest"] = sim_rest.astype(np.float32)
        f["sim/faces"] = np.zeros((1, 3), np.int32)
        f["sim/pinned"] = np.zeros(n_sim, np.uint8)
        f["game/rest"] = rest.astype(np.float32)
        f["game/faces"] = faces.astype(np.int32)
        f["game/uv"] = uv.astype(np.float32)
        f["game/offsets"] = rng.normal(0, 0.005, (N_POSE, n, 3)).astype(np.float32)
        f["game/sim_index"] = sim_index.astype(np.int32)
        f["game/skin_weights"] = np.full((n, 5), 0.2, np.float32)
        f["normals/maps"] = xy.astype(np.float16)
        f["colliders/capsules"] = np.zeros((1, 2, 3), np.float32)
        f["colliders/capsule_radii"] = np.full(1, 0.1, np.float32)
        f["colliders/box_centers"] = np.zeros((1, 3), np.float32)
        f["colliders/box_half_extents"] = np.full((1, 3), 0.1, np.float32)
        f.attrs.update(format=fmt, format_version=version, asset="tube", backend="numpy")
    return path


@pytest.fixture(scope="module")
def bake(tmp_path_factory):
    return write_bake(tmp_path_factory.mktemp("bake") / "tube.h5")


def expected_vertices(bake_path, k):
    with h5py.File(bake_path, "r") as f:
        return f["sim/positions"][k][f["game/sim_index"][()]], f["game/uv"][()], f["normals/maps"][k]


def test_default_poses_files_and_obj_roundtrip(bake, tmp_path):
    out = export_bake(bake, tmp_path / "out")
    names = [p.name for p in out["meshes"]]
    assert names == ["tube_pose0.obj", "tube_pose1.obj", "tube_pose3.obj", "tube_pose4.obj"]
    assert [p.name for p in out["normal_maps"]] == [n.replace(".obj", "_normal.png") for n in names]
    for p in [*out["meshes"], *out["normal_maps"], out["preview"]]:
        assert p.is_file() and p.stat().st_size > 0
    assert not list((tmp_path / "out").glob("*.mtl"))  # OBJs are self-contained
    for k, path in zip([0, 1, 3, 4], out["meshes"]):
        verts, uv, _ = expected_vertices(bake, k)
        mesh = trimesh.load(path, process=False, force="mesh")
        assert len(mesh.vertices) == len(verts) == N_RINGS * (N_AROUND + 1)
        np.testing.assert_allclose(mesh.vertices, verts, atol=1e-6)
        np.testing.assert_allclose(mesh.visual.uv, uv, atol=1e-6)
    preview = np.asarray(Image.open(out["preview"]))
    assert preview.ndim == 3 and preview.shape[0] > 4 * 300 and preview.std() > 10  # not blank


def test_normal_png_decodes_to_map(bake, tmp_path):
    out = export_bake(bake, tmp_path, poses=[2])
    img = np.asarray(Image.open(out["normal_maps"][0]))
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    _, _, xy = expected_vertices(bake, 2)
    xy = xy.astype(np.float64)
    decoded = img[::-1].astype(np.float64) / 255 * 2 - 1  # back to row 0 = v near 0
    z = np.sqrt(np.maximum(0, 1 - (xy**2).sum(-1)))
    tol = 1 / 255 * 2
    np.testing.assert_allclose(decoded[..., :2], xy, atol=tol)
    np.testing.assert_allclose(decoded[..., 2], z, atol=tol)
    assert out["preview"].name == "tube_preview.png"


def test_normal_map_flat_and_orientation():
    xy = np.zeros((2, 3, 2))
    xy[0, :, 1] = 1.0  # row 0 (v near 0) tilted towards +v
    rgb = normal_map_rgb8(xy)
    assert rgb[0].tolist() == [[128, 128, 255]] * 3  # v = 1 row is now the top image row
    assert rgb[1].tolist() == [[128, 255, 128]] * 3


@pytest.mark.parametrize("fmt", ["glb", "ply"])
def test_other_formats_roundtrip(bake, tmp_path, fmt):
    out = export_bake(bake, tmp_path, poses=[4, 1, 4], mesh_format=fmt.upper())
    assert [p.name for p in out["meshes"]] == [f"tube_pose4.{fmt}", f"tube_pose1.{fmt}"]
    mesh = trimesh.load(out["meshes"][0], process=False, force="mesh")
    verts, uv, _ = expected_vertices(bake, 4)
    np.testing.assert_allclose(mesh.vertices, verts, atol=1e-6)
    np.testing.assert_allclose(mesh.visual.uv, uv, atol=1e-6)


@pytest.mark.parametrize("bad", [[5], [0, -1], [100]])
def test_pose_out_of_range(bake, tmp_path, bad):
    with pytest.raises(SwishbenchError, match=r"\[0, 4\]") as err:
        export_bake(bake, tmp_path, poses=bad)
    assert str([p for p in bad if not 0 <= p < N_POSE][0]) in str(err.value)


def test_bad_mesh_format(bake, tmp_path):
    with pytest.raises(SwishbenchError, match="obj, glb, ply"):
        export_bake(bake, tmp_path, mesh_format="stl")


def test_wrong_file(tmp_path):
    with pytest.raises(BakeFileError, match="not a swishbench bake"):
        export_bake(write_bake(tmp_path / "other.h5", fmt="something.else"), tmp_path)
    with pytest.raises(BakeFileError, match="version 4; this swishbench reads version 2 or 3"):
        export_bake(write_bake(tmp_path / "v4.h5", version=4), tmp_path)
    with pytest.raises(BakeFileError):
        export_bake(tmp_path / "missing.h5", tmp_path)
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(BakeFileError):
        export_bake(tmp_path / "junk.h5", tmp_path)
