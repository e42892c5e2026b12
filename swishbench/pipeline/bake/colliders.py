"""Body and equipment colliders: rest definitions, posing by skinning, signed distance.

A body is a chain of capsules along the spine, one per bone; equipment adds capsules
(e.g. a flak jacket's thicker chest shell) and boxes (e.g. a back plate). Colliders are
posed with the same smooth linear-blend skinning as the garment, so cloth and body move
together: capsule end points are skinned, a box's centre is skinned and its orientation is
the rotation part (polar decomposition) of the blended skinning matrix at its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swishbench import kernels
from swishbench.config import Body, Equipment
from swishbench.rig import Skeleton, blend_transforms, skin_weights


@dataclass(frozen=True)
class RestColliders:
    """Colliders at rest [m]: capsules (Cc, 2, 3) + radii (Cc,), boxes centres/half extents (Cb, 3)."""

    capsules: np.ndarray
    radii: np.ndarray
    box_centers: np.ndarray
    box_half: np.ndarray

    @classmethod
    def build(cls, skeleton: Skeleton, body: Body, equipment: list[Equipment]) -> "RestColliders":
        h = np.append(skeleton.joint_heights, skeleton.top)
        caps = [((0.0, h[k], 0.0), (0.0, h[k + 1], 0.0)) for k in range(len(h) - 1)]
        radii = list(body.radii)
        boxes, half = [], []
        def body_radius(y0: float, y1: float) -> float:
            over = [r for k, r in enumerate(body.radii) if h[k] <= max(y0, y1) and h[k + 1] >= min(y0, y1)]
            return max(over or body.radii)

        for item in equipment:
            for c in item.capsules:
                caps.append((c.a, c.b))
                radii.append(c.radius if c.radius is not None else body_radius(c.a[1], c.b[1]) + c.thickness)
            for b in item.boxes:
                cx, cy, cz = b.center
                if b.mount != "absolute":
                    side = -1.0 if b.mount == "back" else 1.0
                    r = body_radius(cy - b.half_extents[1], cy + b.half_extents[1])
                    cz = side * (r + cz + b.half_extents[2])
                boxes.append((cx, cy, cz))
                half.append(b.half_extents)
        return cls(
            capsules=np.asarray(caps, dtype=np.float64).reshape(-1, 2, 3),
            radii=np.asarray(radii, dtype=np.float64),
            box_centers=np.asarray(boxes, dtype=np.float64).reshape(-1, 3),
            box_half=np.asarray(half, dtype=np.float64).reshape(-1, 3),
        )

    @property
    def count(self) -> int:
        return len(self.radii) + len(self.box_half)


@dataclass(frozen=True)
class PosedColliders:
    """Colliders of a batch of poses: capsules (B, Cc, 2, 3), box centres (B, Cb, 3),
    box rotations (B, Cb, 3, 3) (columns are the box's axes in world space)."""

    capsules: np.ndarray
    box_centers: np.ndarray
    box_rot: np.ndarray


class ColliderRig:
    """Poses a set of rest colliders with the skeleton's skinning transforms."""

    def __init__(self, rest: RestColliders, skeleton: Skeleton, sharpness: float = 1.0):
        self.rest = rest
        cap_pts = rest.capsules.reshape(-1, 3)
        self._cap_w = skin_weights(cap_pts[:, 1], skeleton, sharpness)
        self._box_w = skin_weights(rest.box_centers[:, 1], skeleton, sharpness)

    def pose(self, R: np.ndarray, t: np.ndarray) -> PosedColliders:
        """R (B, J, 3, 3), t (B, J, 3): skinning transforms of the joints."""
        batch = R.shape[0]
        A, b = blend_transforms(self._cap_w, R, t)
        caps = np.einsum("bnij,nj->bni", A, self.rest.capsules.reshape(-1, 3)) + b
        Ab, bb = blend_transforms(self._box_w, R, t)
        centers = np.einsum("bnij,nj->bni", Ab, self.rest.box_centers) + bb
        return PosedColliders(caps.reshape(batch, -1, 2, 3), centers, nearest_rotations(Ab))


def nearest_rotations(blended: np.ndarray) -> np.ndarray:
    """The boxes' rotations (B, Cb, 3, 3) from their blended skinning matrices: each
    matrix's nearest rotation (polar factor, by SVD)."""
    if not blended.shape[1]:
        return np.zeros(blended.shape)
    u, _, vt = np.linalg.svd(blended)
    return u @ vt


def _kernel_args(points: np.ndarray, rest: RestColliders, posed: PosedColliders) -> tuple:
    """The compiled kernels' collider arguments: float64, C-contiguous, boxes as (B, Cb, ...)."""
    b = len(points)
    return (np.asarray(rest.radii, np.float64), np.asarray(rest.box_half, np.float64).reshape(-1, 3),
            np.ascontiguousarray(posed.capsules, np.float64),
            np.ascontiguousarray(posed.box_centers, np.float64).reshape(b, len(rest.box_half), 3),
            np.ascontiguousarray(posed.box_rot, np.float64).reshape(b, len(rest.box_half), 3, 3))


def signed_distance(points: np.ndarray, rest: RestColliders, posed: PosedColliders) -> np.ndarray:
    """Signed distance (B, N) of points (B, N, 3) to the union of the posed colliders [m].

    Compiled (``numba_xpbd.signed_distance``, the same bits) where numba is installed, else numpy."""
    compiled = kernels.compiled("numba_xpbd")
    if compiled is not None and points.dtype == np.float64:
        out = np.empty(points.shape[:2])
        compiled.signed_distance(np.ascontiguousarray(points), *_kernel_args(points, rest, posed), out)
        return out
    return signed_distance_numpy(points, rest, posed)


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of a * b over the last axis (3), added left to right: the compiled kernels' order on
    every platform (np.sum and einsum leave theirs to the build)."""
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]


def signed_distance_numpy(points: np.ndarray, rest: RestColliders, posed: PosedColliders) -> np.ndarray:
    """:func:`signed_distance` in numpy (without numba, and the reference its kernel is tested against)."""
    best = np.full(points.shape[:2], np.inf)
    for c in range(len(rest.radii)):
        a = posed.capsules[:, c, 0][:, None, :]
        ab = (posed.capsules[:, c, 1] - posed.capsules[:, c, 0])[:, None, :]
        s = np.clip(_dot3(points - a, ab) / np.maximum(_dot3(ab, ab), 1e-30), 0.0, 1.0)
        q = points - (a + s[..., None] * ab)
        best = np.minimum(best, np.sqrt(_dot3(q, q)) - rest.radii[c])
    for k in range(len(rest.box_half)):
        d = points - posed.box_centers[:, k][:, None]
        rot = posed.box_rot[:, k][:, None]  # (B, 1, 3, 3): local_i = sum_j R[j, i] d_j
        local = np.stack([_dot3(rot[..., :, i], d) for i in range(3)], axis=-1)
        q = np.abs(local) - rest.box_half[k]
        o = np.maximum(q, 0.0)
        inside = np.minimum(np.maximum(np.maximum(q[..., 0], q[..., 1]), q[..., 2]), 0.0)
        best = np.minimum(best, np.sqrt(_dot3(o, o)) + inside)
    return best


def push_out(points: np.ndarray, rest: RestColliders, posed: PosedColliders, thickness: float) -> None:
    """Move points (B, N, 3) in place to at least ``thickness`` off every posed collider.

    Compiled (``numba_xpbd.push_out``, the same bits) where numba is installed, else numpy."""
    compiled = kernels.compiled("numba_xpbd")
    if compiled is not None and points.dtype == np.float64:
        compiled.push_out(points, *_kernel_args(points, rest, posed), float(thickness))
        return
    push_out_numpy(points, rest, posed, thickness)


def push_out_numpy(points: np.ndarray, rest: RestColliders, posed: PosedColliders, thickness: float) -> None:
    """:func:`push_out` in numpy (without numba, and the reference its kernel is tested against)."""
    from swishbench.kernels import numpy_xpbd as k

    free = np.ones(points.shape[:2], dtype=bool)
    before = points.copy()  # with no friction, the previous positions only feed a no-op
    for c in range(len(rest.radii)):
        cap = posed.capsules[:, c]
        k.collide_capsule(points, before, free, cap, cap, rest.radii[c], thickness, 0.0)
    for c in range(len(rest.box_half)):
        ctr, rot = posed.box_centers[:, c], posed.box_rot[:, c]
        k.collide_box(points, before, free, ctr, rot, ctr, rot, rest.box_half[c], thickness, 0.0)
