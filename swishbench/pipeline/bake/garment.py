"""The garment: the bottom half of a jersey, as an in-game mesh and a finer simulation mesh.

The in-game mesh carries UVs, so vertices on a UV seam are duplicated, as in a game
engine. The simulation mesh is the in-game mesh subdivided (trimesh) ``n`` times and then
welded (seam duplicates become one particle), so every in-game vertex is also a sim
particle (``game_to_sim``). The unwelded subdivided mesh keeps UVs; the normal-map baker
rasterises detail heights over it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import trimesh

from swishbench.config import GarmentConfig
from swishbench.errors import ConfigError
from swishbench.kernels.numpy_mesh import vertex_normals  # noqa: F401  (re-exported)
from swishbench.pipeline.bake.colliders import PosedColliders, RestColliders, signed_distance


@dataclass(frozen=True)
class GameMesh:
    rest: np.ndarray  # (N, 3) [m]
    faces: np.ndarray  # (F, 3) int32
    uv: np.ndarray  # (N, 2) in [0, 1]
    periodic_u: bool  # UV wraps around in u (the procedural tube)


@dataclass(frozen=True)
class SimMesh:
    rest: np.ndarray  # (Nsim, 3) welded particles [m]
    faces: np.ndarray  # (Fsim, 3)
    game_to_sim: np.ndarray  # (N,) sim particle of each in-game vertex
    pinned: np.ndarray  # (Nsim,) bool: attached to the chest
    # Unwelded subdivided mesh with UVs, for the normal maps:
    fine_uv: np.ndarray  # (M, 2)
    fine_faces: np.ndarray  # (Ff, 3)
    fine_to_sim: np.ndarray  # (M,) sim particle of each unwelded vertex
    fine_from_game: sp.csr_matrix  # (M, N): rest fine vertex = this @ in-game rest


# ----------------------------------------------------------------------------- in-game mesh
def tube_mesh(cfg: GarmentConfig, colliders: RestColliders) -> GameMesh:
    """A tube from hem to chest fitted over the rest colliders, with a seam at u = 0 = 1."""
    nu, nv = cfg.around, cfg.rings
    theta = 2.0 * np.pi * np.arange(nu + 1) / nu
    heights = np.linspace(cfg.bottom, cfg.top, nv)
    tt, yy = np.meshgrid(theta, heights)  # (nv, nu+1)
    dirs = np.stack([np.sin(tt), np.zeros_like(tt), np.cos(tt)], -1).reshape(-1, 3)
    origins = np.stack([np.zeros_like(yy), yy, np.zeros_like(yy)], -1).reshape(-1, 3)
    # Fitted over the colliders; divided by cos(pi/nu) so that the middle of each polygon
    # edge (and the sim vertex there) also clears them, not only the corners.
    exit_r = _exit_distance(origins, dirs, colliders).reshape(nv, nu + 1)[:, :nu]
    # A collider feature between two rays (a box corner) must be cleared too: take the
    # largest exit distance of each vertex's 3x3 neighbourhood (periodic around the tube).
    padded = np.pad(np.concatenate([exit_r[:, -1:], exit_r, exit_r[:, :1]], axis=1), ((1, 1), (0, 0)), mode="edge")
    cover = np.max([padded[i:i + nv, j:j + nu] for i in range(3) for j in range(3)], axis=0)
    cover = np.concatenate([cover, cover[:, :1]], axis=1).ravel()
    radius = (cover + cfg.ease) / np.cos(np.pi / nu)
    rest = origins + radius[:, None] * dirs
    rest[:, 1] = yy.ravel()
    grid = rest.reshape(nv, nu + 1, 3)
    grid[:, nu] = grid[:, 0]  # the seam column is the same points (sin 2pi is not exactly 0)
    uu, vv = np.meshgrid(np.arange(nu + 1) / nu, np.linspace(0.0, 1.0, nv))
    uv = np.stack([uu, vv], -1).reshape(-1, 2)
    idx = np.arange(nv * (nu + 1)).reshape(nv, nu + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    # Counter-clockwise seen from outside, so face normals point away from the body.
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int32)
    _inflate_until_clear(rest, faces, dirs, colliders, cfg.ease, seam=(idx[:, nu], idx[:, 0]))
    return GameMesh(rest, faces, uv, periodic_u=True)


def _inflate_until_clear(rest, faces, dirs, colliders, ease, seam, rounds=30) -> None:
    """Push vertices out along ``dirs`` until every point of every face clears the colliders.

    Corner and edge features of colliders (a plate's rim) can sit between the vertices;
    each face is sampled at 15 barycentric points, and the vertices of a face that comes
    closer than half the ease are moved out by the shortfall.
    """
    k = np.array([(i, j) for i in range(5) for j in range(5 - i)], dtype=np.float64) / 4.0
    bary = np.stack([1.0 - k.sum(1), k[:, 0], k[:, 1]], 1)  # (15, 3)
    posed = PosedColliders(colliders.capsules[None], colliders.box_centers[None],
                           np.broadcast_to(np.eye(3), (1, len(colliders.box_half), 3, 3)))
    for _ in range(rounds):
        pts = np.einsum("sk,fkd->fsd", bary, rest[faces])
        sd = signed_distance(pts.reshape(1, -1, 3), colliders, posed).reshape(len(faces), -1).min(1)
        short = np.maximum(ease - sd, 0.0)
        if not (sd < 0.5 * ease).any():
            return
        push = np.zeros(len(rest))
        for col in range(3):
            np.maximum.at(push, faces[:, col], short)
        push[seam[0]] = push[seam[1]] = np.maximum(push[seam[0]], push[seam[1]])
        rest += push[:, None] * dirs


def _exit_distance(origins, dirs, colliders: RestColliders, reach=0.8, step=5e-4) -> np.ndarray:
    """Distance along each ray from the spine axis to where it leaves the colliders [m]."""
    posed = PosedColliders(
        colliders.capsules[None], colliders.box_centers[None],
        np.broadcast_to(np.eye(3), (1, len(colliders.box_half), 3, 3)),
    )
    ts = np.arange(0.0, reach, step)
    last_inside = np.zeros(len(origins))
    for chunk in np.array_split(np.arange(len(ts)), max(1, len(ts) // 200)):
        pts = origins[:, None, :] + ts[chunk][None, :, None] * dirs[:, None, :]
        sd = signed_distance(pts.reshape(1, -1, 3), colliders, posed).reshape(len(origins), -1)
        inside = sd <= 0.0
        far = np.where(inside.any(1), ts[chunk][np.where(inside, np.arange(len(chunk)), -1).max(1)], 0.0)
        last_inside = np.maximum(last_inside, far)
    return last_inside + step


def load_user_mesh(path: str) -> GameMesh:
    """An in-game mesh with UVs from OBJ/GLB/PLY (trimesh); metres, y up."""
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ConfigError(f"garment.mesh: cannot load '{path}': {e}") from None
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        raise ConfigError(f"garment.mesh: '{path}' has no per-vertex UVs; the normal maps need them")
    uv = np.asarray(uv, dtype=np.float64)
    if not np.all(np.isfinite(mesh.vertices)) or not np.all(np.isfinite(uv)):
        raise ConfigError(f"garment.mesh: '{path}' has non-finite vertices or UVs")
    if uv.min() < -1e-6 or uv.max() > 1 + 1e-6:
        raise ConfigError(f"garment.mesh: '{path}' UVs must lie in [0, 1], got [{uv.min()}, {uv.max()}]")
    return GameMesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32), np.clip(uv, 0, 1), False)


# ----------------------------------------------------------------------------- sim mesh
def weld(points: np.ndarray, tol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident points. Returns (index of each point's particle, first point of each)."""
    keys = np.round(points / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # particles numbered by first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[inverse.ravel()], first[order]


def subdivide(game: GameMesh, levels: int):
    """Midpoint-subdivide the UV mesh ``levels`` times (trimesh).

    Returns fine positions (M, 3), faces, UVs and the sparse map (M, N) from in-game
    positions to fine positions (original vertices keep their indices).
    """
    verts, faces, uv = game.rest, game.faces, game.uv
    transfer = sp.identity(len(verts), format="csr")
    for _ in range(levels):
        n = len(verts)
        idx = np.arange(n, dtype=np.float64)
        verts_new, faces, attrs = trimesh.remesh.subdivide(
            verts, faces, vertex_attributes={"uv": uv, "i": idx, "i2": idx * idx}
        )
        # Each new vertex is an edge midpoint: from the mean index s and mean square q of
        # its two parents, they are (s -+ sqrt(2q - s^2)) / 2 (exact in float64).
        s, q = 2.0 * attrs["i"][n:], 2.0 * attrs["i2"][n:]
        root = np.sqrt(np.maximum(2.0 * q - s * s, 0.0))
        pa, pb = np.rint((s - root) / 2).astype(np.int64), np.rint((s + root) / 2).astype(np.int64)
        m = len(verts_new)
        rows = np.concatenate([np.arange(n), np.arange(n, m), np.arange(n, m)])
        cols = np.concatenate([np.arange(n), pa, pb])
        vals = np.concatenate([np.ones(n), np.full(m - n, 0.5), np.full(m - n, 0.5)])
        step = sp.csr_matrix((vals, (rows, cols)), shape=(m, n))
        transfer = step @ transfer
        verts, uv = verts_new, attrs["uv"]
    return verts, np.asarray(faces, np.int32), uv, transfer.tocsr()


def build_sim_mesh(game: GameMesh, cfg: GarmentConfig) -> SimMesh:
    fine_pos, fine_faces, fine_uv, transfer = subdivide(game, cfg.subdivisions)
    fine_to_sim, first = weld(fine_pos)
    sim_rest = fine_pos[first]
    sim_faces = fine_to_sim[fine_faces].astype(np.int32)
    top = sim_rest[:, 1].max()
    pinned = sim_rest[:, 1] >= top - cfg.attach_band - 1e-6
    return SimMesh(
        rest=sim_rest, faces=sim_faces, game_to_sim=fine_to_sim[: len(game.rest)].astype(np.int32),
        pinned=pinned, fine_uv=fine_uv, fine_faces=fine_faces,
        fine_to_sim=fine_to_sim.astype(np.int32), fine_from_game=transfer,
    )
