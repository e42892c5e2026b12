import numpy as np
import pytest
import trimesh

from conftest import tiny_config
from swishbench.errors import ConfigError
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.colliders import PosedColliders, signed_distance
from swishbench.pipeline.bake.garment import vertex_normals


def test_in_game_mesh_is_part_of_the_sim_mesh():
    cfg = tiny_config()
    setup = AssetSetup.build(cfg, "default_body")
    g, s = setup.game, setup.sim
    assert len(g.rest) == (cfg.garment.around + 1) * cfg.garment.rings
    np.testing.assert_array_equal(s.rest[s.game_to_sim], g.rest)
    assert len(s.rest) >= 3.5 * len(np.unique(s.game_to_sim))  # one subdivision: ~4x
    # The seam column welds onto the first column.
    assert len(np.unique(s.game_to_sim)) == cfg.garment.around * cfg.garment.rings
    # Fine vertices are the sparse transfer of in-game positions (midpoints).
    np.testing.assert_allclose(s.fine_from_game @ g.rest, s.rest[s.fine_to_sim], atol=1e-12)
    assert np.all((s.fine_uv >= 0) & (s.fine_uv <= 1))


def test_default_quick_mesh_has_swish_size():
    cfg = tiny_config(garment={"around": 40, "rings": 25})
    setup = AssetSetup.build(cfg, "default_body")
    assert abs(len(setup.game.rest) * 12 - 12_000) < 600  # ~12 KB of float32 xyz offsets


@pytest.mark.parametrize("asset", ["default_body", "default_backplate", "default_flak", "heavy_body", "heavy_backplate"])
def test_rest_garment_clears_every_collider(asset):
    setup = AssetSetup.build(tiny_config(bake={"assets": [asset]}), asset)
    c = setup.colliders
    posed = PosedColliders(c.capsules[None], c.box_centers[None], np.broadcast_to(np.eye(3), (1, len(c.box_half), 3, 3)))
    sd = signed_distance(setup.sim.rest[None], c, posed)
    assert sd.min() > 0.0, f"{asset}: rest sim mesh is inside a collider by {-sd.min():.4f} m"
    assert sd.min() < 0.02  # and it is a tight fit


def test_heavy_and_equipment_change_the_colliders():
    radii = {a: AssetSetup.build(tiny_config(bake={"assets": [a]}), a).colliders for a in ("default_body", "heavy_body", "default_backplate", "default_flak")}
    assert (radii["heavy_body"].radii > radii["default_body"].radii).all()
    assert len(radii["default_backplate"].box_half) == 1 and radii["default_backplate"].box_centers[0, 2] < 0  # on the back
    assert len(radii["default_flak"].radii) == 6 and radii["default_flak"].radii[-1] > radii["default_body"].radii.max()


def test_seam_vertices_share_their_normal():
    setup = AssetSetup.build(tiny_config(), "default_body")
    n = vertex_normals(setup.game.rest, setup.game.faces, weld=setup.sim.game_to_sim)
    ids = setup.sim.game_to_sim
    for i in range(len(ids)):
        np.testing.assert_allclose(n[i], n[np.flatnonzero(ids == ids[i])[0]], atol=1e-12)
    radial = setup.game.rest * [1, 0, 1]
    assert (np.sum(n * radial, axis=1) > 0).all()  # outward


def test_user_mesh_replaces_the_tube(tmp_path):
    tube = AssetSetup.build(tiny_config(), "default_body").game
    mesh = trimesh.Trimesh(tube.rest, tube.faces, process=False, visual=trimesh.visual.TextureVisuals(uv=tube.uv))
    path = tmp_path / "jersey.obj"
    mesh.export(path)
    setup = AssetSetup.build(tiny_config(garment={"mesh": str(path)}), "default_body")
    assert len(setup.game.rest) == len(tube.rest)
    np.testing.assert_allclose(np.sort(setup.game.uv, axis=0), np.sort(tube.uv, axis=0), atol=1e-6)
    assert setup.model.pinned.size > 0


def test_user_mesh_without_uv_is_rejected(tmp_path):
    path = tmp_path / "plain.ply"
    trimesh.creation.box().export(path)
    with pytest.raises(ConfigError, match="no per-vertex UVs"):
        AssetSetup.build(tiny_config(garment={"mesh": str(path)}), "default_body")
