"""Swish's runtime stages, numpy float64: the oracle every backend implements.

All stages are batched over players (leading axis P). Shapes:

1. :func:`inference`  rotations (P, 4, 4) -> PCA weights (P, K)
2. :func:`deform`     weights (P, K), rotations (P, 4, 4) -> positions (P, N, 3) [m],
                      unit vertex normals (P, N, 3)
3. :func:`select`     weights (P, K) -> database index (P,) int64
4. :func:`unpack`     index (P,), previous output (P, H, W, 2) -> output (P, H, W, 2)

Rotations are unit quaternions (w, x, y, z) of the four spine joints, local to their
parent, as in the bake file. The model is a :class:`swishbench.pipeline.learn.model.SwishModel`.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf

from swishbench.errors import PoseError
from swishbench.kernels.numpy_mesh import vertex_normals
from swishbench.rig import JOINT_NAMES, SPINE_JOINTS, Skeleton

UNIT_TOLERANCE = 1e-3  # |norm - 1| above this is rejected; below, the quaternion is normalised
UNIT_NORM2 = ((1.0 - UNIT_TOLERANCE) ** 2, (1.0 + UNIT_TOLERANCE) ** 2)  # the same, on the squared norm


# ----------------------------------------------------------------------------- rotations
def validate_rotations(rotations: np.ndarray, stage: str = "inference") -> np.ndarray:
    """Check (P, 4, 4) quaternions; return them normalised, float64.

    Policy: non-finite values, wrong shapes and norms further than ``UNIT_TOLERANCE`` from
    1 are rejected with a message naming the player and joint; the rest are normalised and
    put in one canonical sign (q and -q are one rotation): w > 0, or at w = 0 (a rotation
    of exactly 180 deg) the first non-zero of x, y, z positive. The sign is decided here,
    in float64, so that no backend of lower precision can decide it differently.
    """
    q = np.asarray(rotations, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (len(SPINE_JOINTS), 4):
        raise PoseError(f"{stage}: rotations must have shape (players, 4, 4), got {q.shape}")
    # One pass for the common case (this runs on the host every frame): the squared norm is
    # finite only if every component is, and within [(1 - tol)^2, (1 + tol)^2] only if the
    # norm is within tol of 1; anything else takes the slow path that names the culprit.
    # (min/max and count_nonzero, not np.all/np.any: at one player those wrappers were 8 of
    # the 23 us this took; a NaN makes min or max NaN, so it still takes the slow path.)
    n2 = np.einsum("pjc,pjc->pj", q, q)
    if n2.size and not (n2.min() >= UNIT_NORM2[0] and n2.max() <= UNIT_NORM2[1]):
        _reject(q, stage)
    w = q[..., 0]
    scale = 1.0 / np.sqrt(n2)
    if np.count_nonzero(w) < w.size:  # 180 deg exactly: the sign of the first non-zero of x, y, z decides
        return canonical_sign(q * scale[..., None])
    return q * np.copysign(scale, w)[..., None]


def _reject(q: np.ndarray, stage: str) -> None:
    bad = ~np.isfinite(q).all(axis=-1)
    if bad.any():
        p, j = np.argwhere(bad)[0]
        raise PoseError(f"{stage}: player {p}, joint {SPINE_JOINTS[j]}: rotation is not finite ({q[p, j]})")
    with np.errstate(over="ignore"):  # a huge component reads as norm inf: still "not 1"
        norm = np.linalg.norm(q, axis=-1)
    off = ~(np.abs(norm - 1.0) <= UNIT_TOLERANCE)
    p, j = np.argwhere(off)[0]
    raise PoseError(
        f"{stage}: player {p}, joint {SPINE_JOINTS[j]}: quaternion norm {norm[p, j]:.6g} is not 1 "
        f"(allowed |norm - 1| <= {UNIT_TOLERANCE})"
    )


def canonical_sign(q: np.ndarray) -> np.ndarray:
    """q or -q, whichever has w > 0; at w = 0 the one whose first non-zero x, y, z is > 0."""
    lead = q[..., 0]
    for c in (1, 2, 3):
        lead = np.where(lead == 0.0, q[..., c], lead)
    return np.where((lead < 0.0)[..., None], -q, q)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] (axis x angle) of unit quaternions (..., 4).

    The sign is chosen with w >= 0 (q and -q are one rotation), so the map is continuous
    for rotations below pi: the SwishNet input feature.
    """
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)  # limit 2/w at s -> 0
    return v * scale[..., None]


def quat_exp(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3) [rad]."""
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half)[..., None], r * scale[..., None]], axis=-1)


def check_drama(factor: float) -> None:
    if not np.isfinite(factor) or factor < 0.0:
        raise PoseError(f"drama factor must be finite and >= 0, got {factor}")


def drama(q: np.ndarray, factor: float) -> np.ndarray:
    """The rotations whose rotation vectors are ``factor`` times those of ``q``:
    exp(factor * log q) (factor 1 returns the input unchanged, exactly). Past 180 deg the
    quaternion wraps around; the network's input does not (see :func:`inference`)."""
    check_drama(factor)
    if factor == 1.0:
        return q
    return quat_exp(factor * quat_log(q))


def features(q: np.ndarray, drama_factor: float = 1.0) -> np.ndarray:
    """SwishNet input (P, 12): rotation vectors of the 4 spine joints [rad], times the drama
    factor. The drama scales the rotation vector itself, never re-wrapped through a
    quaternion: a joint dramatised past 180 deg keeps growing in the same direction (then
    the clamp of :func:`inference` holds it at the edge of the trained range) instead of
    jumping to the opposite side."""
    f = quat_log(q).reshape(len(q), -1)
    return f if drama_factor == 1.0 else drama_factor * f


# ----------------------------------------------------------------------------- MLP
def activation(name: str, x: np.ndarray) -> np.ndarray:
    if name == "relu":
        return np.maximum(x, 0.0)
    if name == "elu":
        return np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0)))
    if name == "tanh":
        return np.tanh(x)
    if name == "gelu":  # exact (erf) form, as torch.nn.GELU()
        return 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))
    if name == "silu":
        return x / (1.0 + np.exp(-x))
    raise ValueError(f"unknown activation '{name}'; choose elu, relu, gelu, tanh or silu")


def mlp(x: np.ndarray, weights: list[np.ndarray], biases: list[np.ndarray], act: str) -> np.ndarray:
    """Fully connected network: hidden layers with ``act``, linear output."""
    h = x
    for k, (W, b) in enumerate(zip(weights, biases)):
        h = h @ W.T + b
        if k < len(weights) - 1:
            h = activation(act, h)
    return h


# ----------------------------------------------------------------------------- stages
def inference(rotations: np.ndarray, model, drama_factor: float = 1.0) -> np.ndarray:
    """Skeleton -> SwishNet -> PCA weights (P, K).

    The drama factor scales each joint's rotation vector before the network. Input features
    are clamped to the training range [feature_min, feature_max] (per component) before
    normalising: poses past the training poses, and poses a drama factor pushes past them,
    get the prediction of the nearest point of the trained feature box (clamped, never
    extrapolated), on every backend.
    """
    check_drama(drama_factor)
    q = validate_rotations(rotations)
    f = np.clip(features(q, drama_factor), model.feature_min, model.feature_max)
    z = (f - model.feature_mean) / model.feature_std
    out = mlp(z, model.net_weights, model.net_biases, model.activation)
    return out * model.weight_scale


def transforms(q: np.ndarray, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Skinning transforms (P, 5, 3, 3), (P, 5, 3) of local spine rotations (P, 4, 4)."""
    return skeleton.world_transforms(q)


def decode_offsets(weights: np.ndarray, model) -> np.ndarray:
    """Rest-frame vertex offsets (P, N, 3) [m]: mean + weights . basis."""
    return (model.pca_mean + weights @ model.pca_basis).reshape(len(weights), len(model.rest), 3)


def deform(weights: np.ndarray, rotations: np.ndarray, model, offsets: np.ndarray | None = None):
    """Decode (mean + weights . basis), skin by the pose, recompute vertex normals.

    Returns positions (P, N, 3) [m] and unit normals (P, N, 3); ``offsets`` may pass the
    already decoded offsets (from :func:`decode_offsets`).
    """
    q = validate_rotations(rotations, stage="deform")
    if offsets is None:
        offsets = decode_offsets(weights, model)
    R, t = transforms(q, model.skeleton)
    p, n_vert = len(weights), len(model.rest)
    A = (model.skin_weights @ R.reshape(p, R.shape[1], 9)).reshape(p, n_vert, 3, 3)  # blended LBS matrices
    b = model.skin_weights @ t
    x = model.rest + offsets
    positions = (A[..., 0] * x[..., :1] + A[..., 1] * x[..., 1:2]) + A[..., 2] * x[..., 2:] + b
    return positions, vertex_normals(positions, model.faces, model.weld)


def select(weights: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Index (P,) of the nearest database key (squared Euclidean; ties -> lowest index)."""
    d = np.sum((weights[:, None, :] - keys[None, :, :]) ** 2, axis=-1)
    return np.argmin(d, axis=1)


def decode_map(index: int, codebook: np.ndarray, indices: np.ndarray, height: int, width: int) -> np.ndarray:
    """VQ-decode database map ``index``: (H, W, 2) float64 in [-1, 1]."""
    blocks = dequantize(codebook)[indices[index]]  # (nby, nbx, b, b, 2)
    nby, nbx, bh, bw, c = blocks.shape
    full = blocks.transpose(0, 2, 1, 3, 4).reshape(nby * bh, nbx * bw, c)
    return full[:height, :width]


def dequantize(codebook_u8: np.ndarray) -> np.ndarray:
    """uint8 RG8 texels -> [-1, 1] (0 -> -1, 255 -> 1)."""
    return codebook_u8.astype(np.float64) / 127.5 - 1.0


def unpack(index: np.ndarray, model, previous: np.ndarray, decay: float) -> np.ndarray:
    """Decode each player's selected map and blend it into its output texture.

    ``out = (1 - decay) * decoded + decay * previous``: decay 0 is a plain copy; larger
    decay keeps more of the previous frame, softening pops between database entries.
    """
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"unpack: temporal-filter decay must be in [0, 1), got {decay}")
    h, w = model.map_shape
    out = np.empty_like(previous, dtype=np.float64)
    for p, k in enumerate(np.asarray(index)):
        decoded = decode_map(int(k), model.vq_codebook, model.vq_indices, h, w)
        out[p] = decoded if decay == 0.0 else (1.0 - decay) * decoded + decay * previous[p]
    return out


__all__ = ["inference", "deform", "select", "unpack", "drama", "features", "quat_log", "quat_exp",
           "validate_rotations", "JOINT_NAMES"]
