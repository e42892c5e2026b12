"""Export a bake for a person to look at: posed in-game meshes, normal-map PNGs, a preview.

For each chosen pose ``k`` of ``<asset>.h5`` this writes, into ``out_dir``:

* ``<asset>_pose<k>.obj`` (or ``.glb`` / ``.ply``): the posed in-game mesh
  (``/sim/positions[k][/game/sim_index]``, metres, world space, y up) with its UVs.
  OBJ files are self-contained (``v``/``vt``/``f``, no ``.mtl``); GLB files carry the
  normal map as the material's ``normalTexture``; PLY files store UVs as ``s``/``t``.
* ``<asset>_pose<k>_normal.png``: the tangent-space normal as RGB8, ``(n * 0.5 + 0.5) * 255``
  with Z = sqrt(max(0, 1 - X² - Y²)); rows are flipped so v = 1 is the top image row
  (X along +u is red, Y along +v is green: the OpenGL / glTF "Y up" convention).

and one ``<asset>_preview.png`` grid: per pose, the posed mesh coloured by the offset
magnitude ``|/game/offsets[k]|`` [mm] and its normal map, titled with the pose's split,
twist/side angles [deg], residual [m/s] and flags.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swishbench.errors import SwishbenchError
from swishbench.pipeline.bake.bakefile import open_bake

__all__ = ["export_bake", "MESH_FORMATS", "normal_map_rgb8"]

MESH_FORMATS = ("obj", "glb", "ply")
_FLAG_NAMES = {1: "not settled", 2: "penetrating", 4: "not finite"}
_SPLITS = {0: "train", 1: "test"}


def normal_map_rgb8(xy: np.ndarray) -> np.ndarray:
    """(H, W, 2) tangent-space X, Y in [-1, 1] (row 0 = v near 0) -> (H, W, 3) uint8 image
    with v = 1 in row 0; non-finite texels become the flat normal (128, 128, 255)."""
    xy = np.nan_to_num(np.asarray(xy, np.float32), nan=0.0, posinf=0.0, neginf=0.0).clip(-1, 1)
    z = np.sqrt(np.maximum(0.0, 1.0 - xy[..., 0] ** 2 - xy[..., 1] ** 2))
    n = np.concatenate([xy, z[..., None]], axis=-1)
    return np.round((n * 0.5 + 0.5) * 255.0).clip(0, 255).astype(np.uint8)[::-1]


def _choose_poses(poses, n_pose: int, path) -> list[int]:
    """Validated pose indices (order kept, duplicates dropped); default 4 spread, from 0."""
    if n_pose < 1:
        raise SwishbenchError(f"{path}: the bake has no poses")
    if poses is None:
        return sorted({int(round(x)) for x in np.linspace(0, n_pose - 1, min(4, n_pose))})
    poses = list(poses)
    if not poses:
        raise SwishbenchError(f"{path}: no poses chosen; valid pose indices are [0, {n_pose - 1}]")
    for p in poses:
        if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or not 0 <= p < n_pose:
            raise SwishbenchError(f"{path}: pose index {p!r} is out of range; "
                                  f"valid pose indices are [0, {n_pose - 1}]")
    return list(dict.fromkeys(int(p) for p in poses))


def _pose_title(k: int, split: int, angles: np.ndarray, residual: float, flags: int) -> str:
    """One line: pose, split, per-joint twist / side angles [deg], residual [m/s], flags."""
    deg = np.degrees(angles.astype(np.float64))
    twist = " ".join(f"{a:+.0f}" for a in deg[:, 0])
    side = " ".join(f"{a:+.0f}" for a in deg[:, 1])
    why = ", ".join(name for bit, name in _FLAG_NAMES.items() if flags & bit) or "good"
    return (f"pose {k} ({_SPLITS.get(split, f'split {split}')})   twist [{twist}]°   "
            f"side [{side}]°   residual {residual:.3g} m/s   flags {flags} ({why})")


def _write_preview(path: Path, items: list[dict]) -> None:
    """Render the preview grid with the Agg canvas directly (pyplot's global state untouched)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = Figure(figsize=(11, 4.4 * len(items)), layout="constrained")
    FigureCanvasAgg(fig)
    vmax = max(float(np.nanmax(it["offset_mm"], initial=0.0)) for it in items) or 1.0
    norm = Normalize(0.0, vmax)  # one colour scale for all poses, so they compare
    rows = np.atleast_1d(fig.subfigures(len(items), 1))
    for row, it in zip(rows, items):
        row.suptitle(it["title"], fontsize=9)
        ax3d = row.add_subplot(1, 2, 1, projection="3d")
        ax2d = row.add_subplot(1, 2, 2)
        # world (x, y, z) -> plot (z, x, y): y up, right-handed, character front (+z) toward +X
        v = it["vertices"][:, [2, 0, 1]]
        faces = it["faces"]
        coll = Poly3DCollection(v[faces], cmap="viridis", norm=norm,
                                edgecolor=(0, 0, 0, 0.25), linewidth=0.2)
        coll.set_array(np.nan_to_num(it["offset_mm"][faces].mean(axis=1)))
        ax3d.add_collection3d(coll)
        finite = v[np.all(np.isfinite(v), axis=1)]
        lo, hi = (finite.min(0), finite.max(0)) if len(finite) else (np.zeros(3), np.ones(3))
        centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
        for setter, c in zip((ax3d.set_xlim, ax3d.set_ylim, ax3d.set_zlim), centre):
            setter(c - half, c + half)
        ax3d.set_box_aspect((1, 1, 1))
        ax3d.view_init(elev=15, azim=25)
        ax3d.set_xlabel("z [m]", fontsize=7), ax3d.set_ylabel("x [m]", fontsize=7)
        ax3d.set_zlabel("y [m]", fontsize=7)
        ax3d.tick_params(labelsize=6)
        ax3d.locator_params(nbins=4)
        row.colorbar(coll, ax=ax3d, shrink=0.7, label="|offset| [mm]")
        ax2d.imshow(it["rgb"], extent=(0, 1, 0, 1), origin="upper")
        ax2d.set_xlabel("u"), ax2d.set_ylabel("v")
        ax2d.set_title(f"normal map {it['rgb'].shape[0]}×{it['rgb'].shape[1]} (RGB = XYZ)", fontsize=8)
    fig.savefig(path, dpi=100)


def export_bake(bake_path, out_dir, poses: list[int] | None = None, mesh_format: str = "obj") -> dict:
    """Write meshes, normal-map PNGs and a preview PNG for some poses of one bake file.

    bake_path: the asset's ``.h5`` bake (BakeFileError if missing, corrupt, wrong version).
    out_dir: created if needed.  poses: indices in [0, P-1] (default: 4 spread over the
    file, including 0).  mesh_format: one of ``obj``, ``glb``, ``ply``.
    Returns ``{"meshes": [Path], "normal_maps": [Path], "preview": Path}`` in pose order.
    """
    import trimesh
    from PIL import Image

    fmt = str(mesh_format).lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise SwishbenchError(f"mesh_format {mesh_format!r} is not supported; "
                              f"allowed values are {', '.join(MESH_FORMATS)}")
    out_dir = Path(out_dir)
    with open_bake(bake_path) as f:
        n_pose = f["sim/positions"].shape[0]
        chosen = _choose_poses(poses, n_pose, bake_path)
        asset = f.attrs.get("asset", Path(bake_path).stem)
        asset = (asset.decode() if isinstance(asset, bytes) else str(asset)).replace("/", "_") or "asset"
        faces = f["game/faces"][()].astype(np.int64)
        uv = f["game/uv"][()].astype(np.float64)
        sim_index = f["game/sim_index"][()].astype(np.int64)
        split, angles = f["poses/split"][()], f["poses/angles"][()]
        residual, flags = f["sim/residual"][()], f["sim/flags"][()]
        data = [(k, f["sim/positions"][k][sim_index], f["game/offsets"][k], f["normals/maps"][k])
                for k in chosen]
    out_dir.mkdir(parents=True, exist_ok=True)
    result, items = {"meshes": [], "normal_maps": []}, []
    for k, vertices, offsets, nmap in data:
        stem = out_dir / f"{asset}_pose{k}"
        rgb = normal_map_rgb8(nmap)
        png = stem.with_name(stem.name + "_normal.png")
        Image.fromarray(rgb, "RGB").save(png)
        material = trimesh.visual.material.PBRMaterial(normalTexture=Image.fromarray(rgb, "RGB"))
        mesh = trimesh.Trimesh(vertices.astype(np.float64), faces, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, material=material))
        mesh_path = stem.with_suffix("." + fmt)
        if fmt == "obj":  # v / vt / f only: drop the mtllib/usemtl lines of trimesh's material
            text = trimesh.exchange.obj.export_obj(mesh, include_texture=True, include_normals=False,
                                                   return_texture=False, write_texture=False)
            lines = [ln for ln in text.splitlines() if not ln.startswith(("mtllib", "usemtl"))]
            mesh_path.write_text("\n".join(lines) + "\n")
        else:
            mesh_path.write_bytes(mesh.export(file_type=fmt))
        result["meshes"].append(mesh_path)
        result["normal_maps"].append(png)
        items.append(dict(vertices=vertices, faces=faces, rgb=rgb,
                          offset_mm=np.linalg.norm(offsets.astype(np.float64), axis=-1) * 1e3,
                          title=_pose_title(k, int(split[k]), angles[k], float(residual[k]), int(flags[k]))))
    result["preview"] = out_dir / f"{asset}_preview.png"
    _write_preview(result["preview"], items)
    return result
