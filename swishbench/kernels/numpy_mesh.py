"""Mesh kernels shared by the bake and the runtime reference (numpy, float64)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from swishbench.errors import SwishbenchError


def vertex_normals(positions: np.ndarray, faces: np.ndarray, weld: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted unit vertex normals (..., N, 3) of a triangle mesh, float64.

    ``weld`` (N,) gives vertices that are one point of the surface (UV-seam duplicates)
    the same id, so they get the same normal from the faces on both sides of the seam.
    """
    p0, p1, p2 = (positions[..., faces[:, k], :] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    face_n = np.stack([e1[..., 1] * e2[..., 2] - e1[..., 2] * e2[..., 1],
                       e1[..., 2] * e2[..., 0] - e1[..., 0] * e2[..., 2],
                       e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]], axis=-1)  # |n| = 2 x area
    n_vert, n_face = positions.shape[-2], len(faces)
    ids = np.arange(n_vert) if weld is None else np.asarray(weld)
    n_ids = int(ids.max()) + 1
    incidence = sp.csr_matrix(
        (np.ones(3 * n_face), (ids[faces.T.ravel()], np.tile(np.arange(n_face), 3))), shape=(n_ids, n_face)
    )
    flat = np.moveaxis(face_n, -2, 0).reshape(n_face, -1)
    n = (incidence @ flat)[ids]
    n = np.moveaxis(n.reshape((n_vert,) + face_n.shape[:-2] + (3,)), 0, -2)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)


def angular_error_deg(n_a, n_b) -> np.ndarray:
    """Per-texel angle [deg, float64] between two (..., 2) XY normal maps (Z = sqrt(max(0, 1-x²-y²)))."""
    a, b = np.asarray(n_a, dtype=np.float64), np.asarray(n_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim < 1 or a.shape[-1] != 2:
        raise SwishbenchError(f"n_a and n_b must both have shape (..., 2), got {a.shape} and {b.shape}")

    def xyz(n):
        return np.concatenate([n, np.sqrt(np.maximum(0.0, 1.0 - np.sum(n * n, -1, keepdims=True)))], -1)

    a, b = xyz(a), xyz(b)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)                   # atan2: accurate at tiny angles
    return np.degrees(np.arctan2(cross, np.sum(a * b, -1)))
