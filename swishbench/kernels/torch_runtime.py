"""Swish's four runtime stages in torch: the kernels behind ``TorchRuntime``.

Imported only by :mod:`swishbench.backends.torch_backend` once the torch backend is used
(this module imports torch at its top). Every function reads and writes the runtime's
persistent tensors, never host memory, never synchronises with the host and never
branches on tensor values, so a whole frame can be captured in a CUDA graph and each
stage can be wrapped with ``torch.compile``. Definitions follow
:mod:`swishbench.kernels.runtime_numpy` (the float64 oracle); the differences are in how
things are computed, not in what:

- **Rotation math** (quaternion log/exp for drama and the features, quaternion -> matrix,
  forward kinematics of the 5-joint chain) runs in ``Constants.rot_dtype``: float32 when
  the runtime dtype is float16/bfloat16 (the rotation buffer itself is then float32),
  else the runtime dtype. It is a few hundred flops per player; everything per vertex,
  per texel and the MLP run in the runtime dtype.
- **Deform in a local frame**: the mesh is skinned relative to a constant centre ``c`` of
  its rest bounding box (rest - c, and blended translations b' = R c + t - c), and c is
  added back only when the positions are stored. Same positions in exact arithmetic, but
  the values the normals are computed from are ~0.2 m instead of ~1.3 m, which in float16
  and bfloat16 is 8x the resolution. Face edges are scaled by a power of two (about one
  over the mean rest edge, exact) before the cross product, so float16 neither underflows
  nor loses its subnormal precision in the area-weighted normals.
- **Select** uses ``|k|^2 - 2 w.k`` (one GEMM; ``|w|^2`` is the same for every key) and
  argmin (first index on ties, as numpy).
- **Unpack** gathers the VQ blocks of each player's map and writes them into a 6-D view of
  the textures (no intermediate image) when the map is a whole number of blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

TORCH_DTYPES = {"float64": torch.float64, "float32": torch.float32, "float16": torch.float16,
                "bfloat16": torch.bfloat16}


def rotation_dtype(dtype: torch.dtype) -> torch.dtype:
    """dtype of the rotation buffer and of the quaternion math for a runtime ``dtype``."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _eps(dtype: torch.dtype) -> float:
    """The reference's 1e-12 small-angle threshold, or the smallest normal if it underflows."""
    return max(1e-12, float(torch.finfo(dtype).tiny))


# ----------------------------------------------------------------------------- constants
@dataclass
class Constants:
    """A model's constants on one device (uploaded once)."""

    dtype: torch.dtype
    rot_dtype: torch.dtype
    # inference
    net_weights: list  # (out, in) per layer, runtime dtype
    net_biases: list
    activation: str
    weight_scale: float
    feature_min: torch.Tensor
    feature_max: torch.Tensor
    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    # deform
    pca_mean: torch.Tensor  # (3N,)
    pca_basis: torch.Tensor  # (K, 3N)
    rest_local: torch.Tensor  # (N, 3) rest - centre
    centre: torch.Tensor  # (3,) runtime dtype
    centre_rot: torch.Tensor  # (3,) rot dtype, the same value
    skin_weights: torch.Tensor  # (N, 5)
    joint_heights: torch.Tensor  # (5,) rot dtype
    faces: torch.Tensor  # (3, F) int32: corner k of every face
    face_ids: torch.Tensor  # (3, F) int32: weld id of corner k of every face
    weld: torch.Tensor  # (N,) int32
    n_ids: int
    edge_scale: float  # power of two ~ 1 / mean rest edge
    # select
    keys_t: torch.Tensor  # (K, m)
    keys_sq: torch.Tensor  # (m,)
    # unpack
    codebook: torch.Tensor  # (C, b, b, 2) dequantized to [-1, 1]
    vq_indices: torch.Tensor  # (m, nby, nbx) int32
    map_shape: tuple
    block: int

    def groups(self) -> dict[str, list[torch.Tensor]]:
        """The tensors of each allocation group (keys of ``ALLOCATION_NAMES``)."""
        return {
            "db": [self.codebook, self.vq_indices],
            "keys": [self.keys_t, self.keys_sq],
            "basis": [self.pca_mean, self.pca_basis],
            "mlp": [*self.net_weights, *self.net_biases, self.feature_min, self.feature_max,
                    self.feature_mean, self.feature_std],
            "mesh": [self.rest_local, self.centre, self.centre_rot, self.skin_weights, self.joint_heights,
                     self.faces, self.face_ids, self.weld],
        }


def nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


def upload(model, device: str, dtype: torch.dtype) -> Constants:
    """Cast (on the host, from float64) and upload a SwishModel's constants."""
    rd = rotation_dtype(dtype)

    def put(a, dt=dtype):
        return torch.as_tensor(np.ascontiguousarray(a)).to(device=device, dtype=dt)

    def rounded(a, dt):  # a float64 value exactly representable in dt
        return torch.as_tensor(np.asarray(a, dtype=np.float64)).to(dt).to(torch.float64).numpy()

    rest = np.asarray(model.rest, dtype=np.float64)
    centre = rounded(0.5 * (rest.min(axis=0) + rest.max(axis=0)), dtype)
    faces = np.asarray(model.faces, dtype=np.int64)
    weld = np.asarray(model.weld, dtype=np.int64)
    edges = np.concatenate([rest[faces[:, 1]] - rest[faces[:, 0]], rest[faces[:, 2]] - rest[faces[:, 0]]])
    mean_edge = float(np.mean(np.linalg.norm(edges, axis=1))) if len(edges) else 1.0
    edge_scale = 2.0 ** round(-math.log2(mean_edge)) if mean_edge > 0 else 1.0
    keys = rounded(model.db_keys, dtype)
    h, w = model.map_shape
    block = int(model.vq_codebook.shape[1])
    return Constants(
        dtype=dtype, rot_dtype=rd,
        net_weights=[put(W) for W in model.net_weights], net_biases=[put(b) for b in model.net_biases],
        activation=str(model.activation), weight_scale=float(model.weight_scale),
        feature_min=put(model.feature_min), feature_max=put(model.feature_max),
        feature_mean=put(model.feature_mean), feature_std=put(model.feature_std),
        pca_mean=put(model.pca_mean), pca_basis=put(model.pca_basis),
        rest_local=put(rest - centre), centre=put(centre), centre_rot=put(centre, rd),
        skin_weights=put(model.skin_weights), joint_heights=put(model.joint_heights, rd),
        faces=put(faces.T, torch.int32), face_ids=put(weld[faces].T, torch.int32), weld=put(weld, torch.int32),
        n_ids=int(weld.max()) + 1, edge_scale=float(edge_scale),
        keys_t=put(keys.T), keys_sq=put(np.sum(keys * keys, axis=1)),
        codebook=put(np.asarray(model.vq_codebook, dtype=np.float64) / 127.5 - 1.0),
        vq_indices=put(np.asarray(model.vq_indices, dtype=np.int64), torch.int32),
        map_shape=(int(h), int(w)), block=block,
    )


# ----------------------------------------------------------------------------- rotations
def quat_log(q: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) of unit quaternions (..., 4), w >= 0 branch."""
    eps = _eps(q.dtype)
    q = torch.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = torch.linalg.vector_norm(v, dim=-1)
    angle = 2.0 * torch.atan2(s, q[..., 0])
    big = s > eps
    scale = torch.where(big, angle / torch.where(big, s, torch.ones_like(s)), torch.full_like(s, 2.0))
    return v * scale[..., None]


def quat_exp(r: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) of rotation vectors (..., 3)."""
    eps = _eps(r.dtype)
    angle = torch.linalg.vector_norm(r, dim=-1)
    half = 0.5 * angle
    big = angle > eps
    scale = torch.where(big, torch.sin(half) / torch.where(big, angle, torch.ones_like(angle)),
                        torch.full_like(angle, 0.5))
    return torch.cat([torch.cos(half)[..., None], r * scale[..., None]], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], dim=-2)


def skinning_matrices(q: torch.Tensor, heights: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """(P, 5, 12): per joint the skinning rotation (9, row-major) and the translation of
    the local frame, b' = R c + t - c (see :meth:`Skeleton.world_transforms`)."""
    p = q.shape[0]
    local = quat_to_matrix(q)  # (P, 4, 3, 3)
    eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(p, 3, 3)
    zero = torch.zeros(p, 3, dtype=q.dtype, device=q.device)
    rots, trans = [eye], [zero]
    world_rot = eye
    world_pos = eye[:, :, 1] * heights[0]  # rest position of the pelvis, (0, h0, 0)
    for j in range(1, heights.shape[0]):
        world_pos = world_pos + world_rot[:, :, 1] * (heights[j] - heights[j - 1])
        world_rot = torch.matmul(world_rot, local[:, j - 1])
        t = world_pos - world_rot[:, :, 1] * heights[j]
        # Translation in the frame centred on c: R c + t - c.
        rc = world_rot[:, :, 0] * centre[0] + world_rot[:, :, 1] * centre[1] + world_rot[:, :, 2] * centre[2]
        rots.append(world_rot)
        trans.append(rc + t - centre)
    R = torch.stack(rots, dim=1).reshape(p, -1, 9)
    return torch.cat([R, torch.stack(trans, dim=1)], dim=-1)


# ----------------------------------------------------------------------------- stages
def activation(name: str, x: torch.Tensor) -> torch.Tensor:
    if name == "relu":
        return torch.relu(x)
    if name == "elu":
        return F.elu(x)
    if name == "tanh":
        return torch.tanh(x)
    if name == "gelu":
        return F.gelu(x)  # exact (erf) form
    if name == "silu":
        return F.silu(x)
    raise ValueError(f"unknown activation '{name}'; choose elu, relu, gelu, tanh or silu")


def inference(weights: torch.Tensor, rotations: torch.Tensor, c: Constants, drama: float) -> None:
    """rotations (P, 4, 4) -> weights (P, K), in place."""
    q = rotations
    if drama != 1.0:
        q = quat_exp(drama * quat_log(q))
    f = quat_log(q).reshape(q.shape[0], -1).to(c.dtype)
    f = torch.clamp(f, c.feature_min, c.feature_max)
    h = (f - c.feature_mean) / c.feature_std
    last = len(c.net_weights) - 1
    for k, (W, b) in enumerate(zip(c.net_weights, c.net_biases)):
        h = torch.addmm(b, h, W.t())
        if k < last:
            h = activation(c.activation, h)
    torch.mul(h, c.weight_scale, out=weights)


def deform(offsets: torch.Tensor, positions: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor,
           rotations: torch.Tensor, c: Constants) -> None:
    """weights (P, K), rotations (P, 4, 4) -> offsets, positions, normals (P, N, 3), in place."""
    p = weights.shape[0]
    torch.addmm(c.pca_mean, weights, c.pca_basis, out=offsets.view(p, -1))
    x = c.rest_local + offsets  # rest-frame points relative to the centre
    M = skinning_matrices(rotations, c.joint_heights, c.centre_rot).to(c.dtype)  # (P, 5, 12)
    AB = torch.matmul(c.skin_weights, M)  # (P, N, 12): blended LBS matrix (9) and translation (3)
    # Skinned point: A x + b, column by column (A[:, :, k] = AB[..., k:9:3]).
    pos = AB[..., 9:] + AB[..., 0:9:3] * x[..., 0:1] + AB[..., 1:9:3] * x[..., 1:2] + AB[..., 2:9:3] * x[..., 2:3]
    torch.add(pos, c.centre, out=positions)
    # Area-weighted vertex normals over faces, accumulated by weld id (seam duplicates share).
    p0 = pos.index_select(1, c.faces[0])
    e1 = (pos.index_select(1, c.faces[1]) - p0) * c.edge_scale
    e2 = (pos.index_select(1, c.faces[2]) - p0) * c.edge_scale
    face_n = torch.linalg.cross(e1, e2, dim=-1)  # (P, F, 3), length 2 x area x scale^2
    acc = torch.zeros((p, c.n_ids, 3), dtype=pos.dtype, device=pos.device)
    for k in range(3):
        acc = acc.index_add(1, c.face_ids[k], face_n)
    norm = torch.linalg.vector_norm(acc, dim=-1, keepdim=True).clamp_min(float(torch.finfo(pos.dtype).tiny))
    normals.copy_((acc / norm).index_select(1, c.weld))


def select(index: torch.Tensor, weights: torch.Tensor, c: Constants) -> None:
    """weights (P, K) -> index (P,) of the nearest key, in place."""
    d = torch.addmm(c.keys_sq, weights, c.keys_t, alpha=-2.0)  # |k|^2 - 2 w.k
    index.copy_(torch.argmin(d, dim=1))


def unpack(textures: torch.Tensor, index: torch.Tensor, c: Constants, decay: float) -> None:
    """VQ-decode each player's map and blend it into textures (P, H, W, 2), in place."""
    p = textures.shape[0]
    h, w = c.map_shape
    b = c.block
    nby, nbx = c.vq_indices.shape[1:]
    blocks = c.codebook.index_select(0, c.vq_indices.index_select(0, index).reshape(-1))
    src = blocks.view(p, nby, nbx, b, b, 2).permute(0, 1, 3, 2, 4, 5)  # (P, nby, b, nbx, b, 2)
    if nby * b == h and nbx * b == w:
        dst = textures.view(p, nby, b, nbx, b, 2)
    else:
        src = src.reshape(p, nby * b, nbx * b, 2)[:, :h, :w]
        dst = textures
    if decay == 0.0:
        dst.copy_(src)
    else:
        dst.mul_(decay).add_(src, alpha=1.0 - decay)


__all__ = ["TORCH_DTYPES", "Constants", "upload", "rotation_dtype", "inference", "deform", "select", "unpack",
           "quat_log", "quat_exp", "quat_to_matrix", "skinning_matrices", "nbytes"]
