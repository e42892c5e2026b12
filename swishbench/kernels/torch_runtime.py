"""Swish's four runtime stages in torch: the kernels behind ``TorchRuntime``.

Imported only by :mod:`swishbench.backends.torch_backend` once the torch backend is used
(this module imports torch at its top). The stage functions read and write the runtime's
persistent tensors, never host memory; they never synchronise with the host and never
branch on tensor values, so a whole frame can be captured in a CUDA graph and each stage
can be wrapped with ``torch.compile``. Definitions follow
:mod:`swishbench.kernels.numpy_runtime` (the float64 oracle); the differences are in how
things are computed, not in what:

- **Compute dtype = storage dtype** everywhere, rotations and quaternion math included
  (float32 rotations were measured: not needed for the conformance tolerances in
  float16/bfloat16; they only halve the float16 position error). The 1e-12 small-angle
  threshold of the quaternion log/exp becomes the smallest normal number where 1e-12
  underflows (float16).
- **Deform runs vertex-major**: inside the stage every per-vertex quantity is laid out
  (N, 3, P) (players innermost, contiguous), so every elementwise op, gather and the
  normal accumulation vectorise over players; the contract's (P, N, 3) buffers are
  written by one 2-D transpose at the end. The PCA decode is one GEMM
  (basis^T (3N, K) @ weights^T) and the skin-weight blend of the 5 joint transforms one
  GEMM (skin weights (N, 5) @ (5, 12 P)), both cuBLAS on GPU.
- **Deform in a local frame**: the mesh is skinned relative to a constant centre ``c`` of
  its rest bounding box (rest - c, and blended translations b' = R c + t - c); c is added
  back when the positions are stored. Same positions in exact arithmetic, but the values
  the normals are computed from are ~0.2 m instead of ~1.3 m (8x the resolution in
  float16/bfloat16). In float16, face edges are also scaled by a power of two (about one
  over the mean rest edge: exact) before the cross product, so the area-weighted normals
  and their squared norms neither underflow nor lose precision to subnormals.
- **Normals** are accumulated by gathering, for every weld id, its (at most V) incident
  faces' normals from a padded incidence table (padding points at a zero face row) and
  summing them in face order: deterministic on CPU and CUDA (no atomics), and faster
  than ``index_add_`` on CPU.
- **Mixed-precision option**: ``upload(..., deform_dtype=torch.float32)`` runs the whole
  deform stage (PCA decode, forward kinematics, skinning, normals) in float32 and only
  stores offsets, positions and normals in the runtime dtype.
- **Select** uses ``|k|^2 - 2 w.k`` (one GEMM; ``|w|^2`` is the same for every key) and
  argmin (first index on ties, as numpy).
- **Unpack** gathers the VQ blocks of each player's map and writes them into a 6-D view of
  the textures (no intermediate image) when the map is a whole number of blocks.

Workspace: in eager mode the large temporaries of deform and unpack live in preallocated
tensors (:func:`workspace`, passed as ``ws``) written with ``out=``, so a steady-state
frame allocates almost nothing (CPU: no page faults on fresh buffers). Under
``torch.compile`` the runtime passes ``ws=None``: the same code then creates its
intermediates, which inductor fuses away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

TORCH_DTYPES = {"float64": torch.float64, "float32": torch.float32, "float16": torch.float16,
                "bfloat16": torch.bfloat16}


def _eps(dtype: torch.dtype) -> float:
    """The reference's 1e-12 small-angle threshold, or the smallest normal if it underflows."""
    return max(1e-12, float(torch.finfo(dtype).tiny))


def _tiny(dtype: torch.dtype) -> float:
    """The reference's 1e-30 floor of a normal's length, or the smallest normal number."""
    return max(1e-30, float(torch.finfo(dtype).tiny))


def nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


# ----------------------------------------------------------------------------- constants
@dataclass
class Constants:
    """A model's constants on one device (uploaded once)."""

    dtype: torch.dtype
    deform_dtype: torch.dtype
    # inference (runtime dtype)
    net_weights: list  # (out, in) per layer
    net_biases: list
    activation: str
    weight_scale: float
    feature_min: torch.Tensor
    feature_max: torch.Tensor
    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    # deform (deform dtype); vertex-major: row 3n + k is component k of vertex n
    pca_basis_t: torch.Tensor  # (3N, K)
    pca_mean_col: torch.Tensor  # (3N, 1)
    rest_col: torch.Tensor  # (3N, 1) rest - centre
    centre: torch.Tensor  # (3,)
    centre_row: torch.Tensor  # (1, 3N) the centre tiled over vertices
    skin_weights: torch.Tensor  # (N, 5)
    joint_heights: torch.Tensor  # (5,)
    faces: torch.Tensor  # (3, F) int32: corner k of every face
    incident: torch.Tensor  # (V, n_ids) int32: k-th incident face of each weld id, F = none
    weld: torch.Tensor  # (N,) int32
    n_vertices: int
    n_faces: int
    n_ids: int
    edge_scale: float  # power of two ~ 1 / mean rest edge in float16, else 1
    # select (runtime dtype)
    keys_t: torch.Tensor  # (K, m)
    keys_sq: torch.Tensor  # (m,)
    # unpack (runtime dtype)
    codebook: torch.Tensor  # (C, b, b, 2) dequantized to [-1, 1]
    vq_indices: torch.Tensor  # (m, nby, nbx) int32
    map_shape: tuple
    block: int

    def groups(self) -> dict[str, list[torch.Tensor]]:
        """The tensors of each allocation group (keys of ``ALLOCATION_NAMES``)."""
        return {
            "db": [self.codebook, self.vq_indices],
            "keys": [self.keys_t, self.keys_sq],
            "basis": [self.pca_mean_col, self.pca_basis_t],
            "mlp": [*self.net_weights, *self.net_biases, self.feature_min, self.feature_max,
                    self.feature_mean, self.feature_std],
            "mesh": [self.rest_col, self.centre, self.centre_row, self.skin_weights, self.joint_heights,
                     self.faces, self.incident, self.weld],
        }


def incidence_table(faces: np.ndarray, weld: np.ndarray, n_ids: int) -> np.ndarray:
    """(V, n_ids): the faces touching each weld id, in face order, padded with len(faces)."""
    ids = weld[faces].ravel()  # weld id of corner (f, k), in face order
    face = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(ids, kind="stable")
    ids, face = ids[order], face[order]
    counts = np.bincount(ids, minlength=n_ids)
    slot = np.arange(len(ids)) - np.repeat(np.cumsum(counts) - counts, counts)
    table = np.full((max(1, int(counts.max(initial=0))), n_ids), len(faces), dtype=np.int64)
    table[slot, ids] = face
    return table


def local_frame(model, deform_dtype: torch.dtype) -> tuple[np.ndarray, float]:
    """The deform stage's local frame: the rest bounding box's centre (float64, exactly
    representable in ``deform_dtype``) and the power-of-two scale of face edges before the
    cross product (about one over the mean rest edge in float16, else 1)."""
    rest = np.asarray(model.rest, dtype=np.float64)
    centre = torch.as_tensor(0.5 * (rest.min(axis=0) + rest.max(axis=0))).to(deform_dtype).to(torch.float64).numpy()
    faces = np.asarray(model.faces, dtype=np.int64)
    edge_scale = 1.0
    if deform_dtype == torch.float16 and len(faces):
        edges = np.concatenate([rest[faces[:, 1]] - rest[faces[:, 0]], rest[faces[:, 2]] - rest[faces[:, 0]]])
        mean_edge = float(np.mean(np.linalg.norm(edges, axis=1)))
        edge_scale = 2.0 ** round(-math.log2(mean_edge)) if mean_edge > 0 else 1.0
    return centre, float(edge_scale)


def upload(model, device: str, dtype: torch.dtype, deform_dtype: torch.dtype | None = None) -> Constants:
    """Cast (on the host, from float64) and upload a SwishModel's constants.

    ``deform_dtype`` (default: ``dtype``) is the dtype the deform stage computes in.
    """
    dd = deform_dtype or dtype

    def put(a, dt=dtype):
        return torch.as_tensor(np.ascontiguousarray(a)).to(device=device, dtype=dt)

    def rounded(a, dt):  # a float64 value exactly representable in dt
        return torch.as_tensor(np.asarray(a, dtype=np.float64)).to(dt).to(torch.float64).numpy()

    rest = np.asarray(model.rest, dtype=np.float64)
    n = len(rest)
    centre, edge_scale = local_frame(model, dd)
    faces = np.asarray(model.faces, dtype=np.int64)
    weld = np.asarray(model.weld, dtype=np.int64)
    n_ids = int(weld.max()) + 1
    keys = rounded(model.db_keys, dtype)
    h, w = model.map_shape
    return Constants(
        dtype=dtype, deform_dtype=dd,
        net_weights=[put(W) for W in model.net_weights], net_biases=[put(b) for b in model.net_biases],
        activation=str(model.activation), weight_scale=float(model.weight_scale),
        feature_min=put(model.feature_min), feature_max=put(model.feature_max),
        feature_mean=put(model.feature_mean), feature_std=put(model.feature_std),
        pca_basis_t=put(np.asarray(model.pca_basis).T, dd), pca_mean_col=put(np.asarray(model.pca_mean)[:, None], dd),
        rest_col=put((rest - centre).reshape(-1, 1), dd), centre=put(centre, dd),
        centre_row=put(np.tile(centre, n)[None, :], dd),
        skin_weights=put(model.skin_weights, dd), joint_heights=put(model.joint_heights, dd),
        faces=put(faces.T, torch.int32), incident=put(incidence_table(faces, weld, n_ids), torch.int32),
        weld=put(weld, torch.int32), n_vertices=n, n_faces=len(faces), n_ids=n_ids, edge_scale=float(edge_scale),
        keys_t=put(keys.T), keys_sq=put(np.sum(keys * keys, axis=1)),
        codebook=put(np.asarray(model.vq_codebook, dtype=np.float64) / 127.5 - 1.0),
        vq_indices=put(np.asarray(model.vq_indices, dtype=np.int64), torch.int32),
        map_shape=(int(h), int(w)), block=int(model.vq_codebook.shape[1]),
    )


# ----------------------------------------------------------------------------- workspace
def _specs(c: Constants, players: int) -> dict[str, tuple[tuple[int, ...], torch.dtype, bool]]:
    """name -> (shape, dtype, zero-initialised) of each stage temporary."""
    n, f, ids, p, dd = c.n_vertices, c.n_faces, c.n_ids, players, c.deform_dtype
    nby, nbx = c.vq_indices.shape[1:]
    b = c.block
    return {
        "x": ((3 * n, p), dd, False),  # offsets, then rest-frame points (3N, P)
        "ab": ((n, 12 * p), dd, False),  # blended LBS rotation (9) and translation (3) per vertex
        "pos": ((n, 3, p), dd, False),  # skinned points in the local frame
        "p0": ((f, 3, p), dd, False),
        "e1": ((f, 3, p), dd, False),
        "e2": ((f, 3, p), dd, False),
        "fn": ((f + 1, 3, p), dd, True),  # face normals; row f stays zero (the padding face)
        "acc": ((ids, 3, p), dd, False),
        "tmp": ((ids, 3, p), dd, False),
        "len": ((ids, p), dd, False),
        "nt": ((n, 3, p), dd, False),
        "blk": ((p, nby, nbx), torch.int32, False),
        "blocks": ((p * nby * nbx, b, b, 2), c.dtype, False),
    }


UNPACK_TEMPORARIES = ("blk", "blocks")


CPU_BLOCK = 1024  # players an eager CPU deform/unpack works on at once (its workspace: ~0.2 GB, not ~3 GB at 16384)


def block_players(device, players: int) -> int:
    """Players a workspace holds: all of them on a GPU (one launch each), ``CPU_BLOCK`` on
    the CPU (the stages then run block after block, each player's result unchanged)."""
    return players if torch.device(device).type != "cpu" else min(players, CPU_BLOCK)


def workspace(c: Constants, device, mesh_players: int, normal_players: int) -> dict[str, torch.Tensor]:
    """Preallocated temporaries for eager mode: deform's for ``mesh_players``, unpack's for
    ``normal_players`` (none for a stage with no players), at most a block of them
    (:func:`block_players`)."""
    make = {True: torch.zeros, False: torch.empty}
    out = {}
    for unpack, players in ((False, mesh_players), (True, normal_players)):
        if players:
            players = block_players(device, players)
            out.update({k: make[z](shape, dtype=dt, device=device) for k, (shape, dt, z) in _specs(c, players).items()
                        if (k in UNPACK_TEMPORARIES) == unpack})
    return out


def _fit(ws: dict, c: Constants, players: int) -> dict:
    """Views of the workspace for ``players`` (at most its capacity): each temporary's first
    elements, shaped for that count; the face-normal padding row zeroed again (at another
    count it lies where a smaller view's rows were written)."""
    views = {}
    for k, (shape, _, _) in _specs(c, players).items():
        if k in ws:
            views[k] = ws[k] if tuple(ws[k].shape) == shape else ws[k].view(-1)[:math.prod(shape)].view(shape)
    if "fn" in views and views["fn"] is not ws["fn"]:
        views["fn"][c.n_faces].zero_()
    return views


def _capacity(ws: dict, name: str) -> int:
    """Players the workspace holds for a stage: x is (3N, P), blk (P, nby, nbx)."""
    return ws[name].shape[1] if name == "x" else ws[name].shape[0]


def deform_blocks(offsets, positions, normals, weights, rotations, c: Constants, ws: dict | None = None) -> None:
    """:func:`deform`, a workspace's capacity of players at a time (all at once without one)."""
    p = weights.shape[0]
    cap = p if ws is None else _capacity(ws, "x")
    if cap >= p:
        return deform(offsets, positions, normals, weights, rotations, c, ws)
    for s in range(0, p, cap):
        e = min(p, s + cap)
        deform(offsets[s:e], positions[s:e], normals[s:e], weights[s:e], rotations[s:e], c, _fit(ws, c, e - s))


def unpack_blocks(textures, index, c: Constants, decay: float, ws: dict | None = None) -> None:
    """:func:`unpack`, a workspace's capacity of players at a time (all at once without one)."""
    p = textures.shape[0]
    cap = p if ws is None else _capacity(ws, "blk")
    if cap >= p:
        return unpack(textures, index, c, decay, ws)
    for s in range(0, p, cap):
        e = min(p, s + cap)
        unpack(textures[s:e], index[s:e], c, decay, _fit(ws, c, e - s))


def _get(ws, specs, name, device):
    if ws is not None:
        return ws[name]
    shape, dt, zero = specs[name]
    return (torch.zeros if zero else torch.empty)(shape, dtype=dt, device=device)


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
    """(P, 5, 12): per joint the skinning rotation (9, row-major) and the translation of the
    local frame, b' = R c + t - c (forward kinematics of :meth:`Skeleton.world_transforms`:
    pelvis identity, each joint follows its parent's rotation)."""
    p = q.shape[0]
    local = quat_to_matrix(q)  # (P, 4, 3, 3)
    eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(p, 3, 3)
    rots, trans = [eye], [torch.zeros(p, 3, dtype=q.dtype, device=q.device)]
    world_rot = eye
    world_pos = eye[:, :, 1] * heights[0]  # rest position of the pelvis, (0, h0, 0)
    for j in range(1, heights.shape[0]):
        world_pos = world_pos + world_rot[:, :, 1] * (heights[j] - heights[j - 1])
        world_rot = torch.matmul(world_rot, local[:, j - 1])
        t = world_pos - world_rot[:, :, 1] * heights[j]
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
    """rotations (P, 4, 4) -> weights (P, K), in place. The features are computed in the
    rotations' precision (float32 for half runtimes) and enter the network in its dtype."""
    q = rotations
    f = quat_log(q).reshape(q.shape[0], -1)
    if drama != 1.0:  # scales the rotation vector, never re-wrapped (numpy_runtime.features)
        f = f * drama
    f = torch.clamp(f, c.feature_min.to(f.dtype), c.feature_max.to(f.dtype))
    h = ((f - c.feature_mean.to(f.dtype)) / c.feature_std.to(f.dtype)).to(c.dtype)
    last = len(c.net_weights) - 1
    for k, (W, b) in enumerate(zip(c.net_weights, c.net_biases)):
        h = torch.addmm(b, h, W.t())
        if k < last:
            h = activation(c.activation, h)
    torch.mul(h, c.weight_scale, out=weights)


def deform(offsets: torch.Tensor, positions: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor,
           rotations: torch.Tensor, c: Constants, ws: dict | None = None) -> None:
    """weights (P, K), rotations (P, 4, 4) -> offsets, positions, normals (P, N, 3), in place."""
    p, n, nf = weights.shape[0], c.n_vertices, c.n_faces
    dd, dev = c.deform_dtype, weights.device
    specs = _specs(c, p) if ws is None else None

    def buf(name):
        return _get(ws, specs, name, dev)

    # PCA decode, vertex-major (3N, P); the offsets buffer gets its (P, 3N) transpose.
    x = torch.addmm(c.pca_mean_col, c.pca_basis_t, weights.to(dd).t(), out=buf("x"))
    offsets.view(p, -1).copy_(x.t())
    x = x.add_(c.rest_col).view(n, 3, p)  # rest - centre + offsets
    # Blended skinning transform per vertex: ab[:, 3a + b] = A[a, b], ab[:, 9 + a] = b'[a].
    M = skinning_matrices(rotations.to(dd), c.joint_heights, c.centre)  # (P, 5, 12)
    ab = torch.mm(c.skin_weights, M.permute(1, 2, 0).reshape(M.shape[1], -1), out=buf("ab")).view(n, 12, p)
    pos = torch.mul(ab[:, 0:9:3], x[:, 0:1], out=buf("pos"))  # column b of A times x_b, summed
    pos.addcmul_(ab[:, 1:9:3], x[:, 1:2]).addcmul_(ab[:, 2:9:3], x[:, 2:3]).add_(ab[:, 9:12])
    # Area-weighted vertex normals: face normals, summed per weld id, normalised, gathered.
    p0 = torch.index_select(pos, 0, c.faces[0], out=buf("p0"))
    e1 = torch.index_select(pos, 0, c.faces[1], out=buf("e1")).sub_(p0)
    e2 = torch.index_select(pos, 0, c.faces[2], out=buf("e2")).sub_(p0)
    if c.edge_scale != 1.0:
        e1.mul_(c.edge_scale)
        e2.mul_(c.edge_scale)
    cross = ((1, 2), (2, 0), (0, 1))  # component a of e1 x e2 = e1_i e2_j - e1_j e2_i
    if ws is None:  # functional (torch.compile takes no out= into strided views)
        fn = torch.cat([torch.stack([e1[:, i] * e2[:, j] - e1[:, j] * e2[:, i] for i, j in cross], 1),
                        torch.zeros((1, 3, p), dtype=dd, device=dev)])
    else:
        fn = ws["fn"]
        for a, (i, j) in enumerate(cross):
            torch.mul(e1[:, i], e2[:, j], out=fn[:nf, a]).addcmul_(e1[:, j], e2[:, i], value=-1.0)
    acc = torch.index_select(fn, 0, c.incident[0], out=buf("acc"))
    tmp = buf("tmp")
    for k in range(1, c.incident.shape[0]):
        acc.add_(torch.index_select(fn, 0, c.incident[k], out=tmp))
    length = torch.mul(acc[:, 0], acc[:, 0], out=buf("len"))
    length.addcmul_(acc[:, 1], acc[:, 1]).addcmul_(acc[:, 2], acc[:, 2]).sqrt_().clamp_min_(_tiny(dd))
    acc.div_(length[:, None])
    nt = torch.index_select(acc, 0, c.weld, out=buf("nt"))
    normals.view(p, -1).copy_(nt.view(-1, p).t())
    torch.add(pos.view(-1, p).t(), c.centre_row, out=positions.view(p, -1))


def select(index: torch.Tensor, weights: torch.Tensor, c: Constants) -> None:
    """weights (P, K) -> index (P,) of the nearest key, in place."""
    d = torch.addmm(c.keys_sq, weights, c.keys_t, alpha=-2.0)  # |k|^2 - 2 w.k
    torch.argmin(d, dim=1, out=index)


def unpack(textures: torch.Tensor, index: torch.Tensor, c: Constants, decay: float, ws: dict | None = None) -> None:
    """VQ-decode each player's map and blend it into textures (P, H, W, 2), in place."""
    p = textures.shape[0]
    h, w = c.map_shape
    b = c.block
    nby, nbx = c.vq_indices.shape[1:]
    specs = _specs(c, p) if ws is None else None
    blk = torch.index_select(c.vq_indices, 0, index, out=_get(ws, specs, "blk", textures.device))
    blocks = torch.index_select(c.codebook, 0, blk.view(-1), out=_get(ws, specs, "blocks", textures.device))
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


__all__ = ["TORCH_DTYPES", "Constants", "local_frame", "upload", "workspace", "incidence_table", "inference", "deform", "select",
           "unpack", "quat_log", "quat_exp", "quat_to_matrix", "skinning_matrices", "nbytes"]


# ----------------------------------------------------------------------------- dynamics
@dataclass
class DynamicsConstants:
    """A model's dynamics stage on one device: the network in the runtime dtype, the
    normalisation and limits in the state's (features') dtype."""

    net_weights: list  # (out, in)
    net_biases: list
    skip_weight: torch.Tensor  # (K, D)
    skip_bias: torch.Tensor
    activation: str
    residual_limit: torch.Tensor  # (K,), runtime dtype
    velocity_std: torch.Tensor  # (12,), state dtype from here on
    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    feature_min: torch.Tensor
    feature_max: torch.Tensor
    velocity_limit: torch.Tensor
    fps: float
    residual_scale: float
    teleport_rad: float

    def tensors(self) -> list[torch.Tensor]:
        return [*self.net_weights, *self.net_biases, self.skip_weight, self.skip_bias, self.residual_limit,
                self.velocity_std, self.feature_mean, self.feature_std, self.feature_min, self.feature_max,
                self.velocity_limit]


def upload_dynamics(dyn, device: str, dtype: torch.dtype, state_dtype: torch.dtype) -> DynamicsConstants:
    def put(a, dt=dtype):
        return torch.as_tensor(np.ascontiguousarray(a)).to(device=device, dtype=dt)

    return DynamicsConstants(
        net_weights=[put(W) for W in dyn.net_weights], net_biases=[put(b) for b in dyn.net_biases],
        skip_weight=put(dyn.skip_weight), skip_bias=put(dyn.skip_bias), activation=str(dyn.activation),
        residual_limit=put(dyn.residual_limit), velocity_std=put(dyn.velocity_std, state_dtype),
        feature_mean=put(dyn.feature_mean, state_dtype), feature_std=put(dyn.feature_std, state_dtype),
        feature_min=put(dyn.feature_min, state_dtype), feature_max=put(dyn.feature_max, state_dtype),
        velocity_limit=put(dyn.velocity_limit, state_dtype), fps=float(dyn.fps),
        residual_scale=float(dyn.residual_scale), teleport_rad=float(dyn.teleport_rad))


def dynamics(weights: torch.Tensor, rotations: torch.Tensor, state: torch.Tensor, d: DynamicsConstants) -> None:
    """The dynamics stage (kernels/numpy_dynamics.py), in place on weights (P, K) and state
    (P, 2K + 25): features, velocities and the restart test in the state's dtype (float32 for
    half runtimes), the network in the weights'. No host synchronisation (a CUDA graph
    captures it): the restart is a select, not a branch."""
    p, k = weights.shape
    nf = 12
    f = quat_log(rotations.to(state.dtype)).reshape(p, nf)
    r1, r2 = state[:, :k], state[:, k:2 * k]
    f1, f2, warm = state[:, 2 * k:2 * k + nf], state[:, 2 * k + nf:2 * k + 2 * nf], state[:, 2 * k + 2 * nf:]
    moved = torch.abs(f - f1) <= d.teleport_rad  # False for a jump (and a NaN)
    finite = torch.all(torch.isfinite(state), dim=1, keepdim=True)  # a NaN in the state never persists
    cold = (warm == 0.0) | ~torch.all(moved, dim=1, keepdim=True) | ~finite
    zero = torch.zeros((), dtype=state.dtype, device=state.device)
    r1, r2 = torch.where(cold, zero, r1), torch.where(cold, zero, r2)
    f1, f2 = torch.where(cold, f, f1), torch.where(cold, f, f2)
    v0 = torch.clamp((f - f1) * d.fps, -d.velocity_limit, d.velocity_limit)
    v1 = torch.clamp((f1 - f2) * d.fps, -d.velocity_limit, d.velocity_limit)
    s = d.residual_scale
    pose = torch.clamp(f, d.feature_min, d.feature_max)
    x = torch.cat([r1 / s, r2 / s, v0 / d.velocity_std, v1 / d.velocity_std, (pose - d.feature_mean) / d.feature_std],
                  dim=1).to(weights.dtype)
    h = x
    last = len(d.net_weights) - 1
    for i, (W, b) in enumerate(zip(d.net_weights, d.net_biases)):
        h = torch.addmm(b, h, W.t())
        if i < last:
            h = activation(d.activation, h)
    y = h + torch.addmm(d.skip_bias, x, d.skip_weight.t())
    r = torch.clamp(y * s, -d.residual_limit, d.residual_limit)
    weights.add_(r)
    state.copy_(torch.cat([r.to(state.dtype), r1, f, f1, torch.ones_like(warm)], dim=1))
