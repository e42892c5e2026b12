"""Swish's four runtime stages as Triton kernels, for the torch backend's ``triton`` option.

The torch stages of :mod:`swishbench.kernels.torch_runtime` are built from torch ops: on a
GPU at 93 players a frame is ~30 launches when compiled, ~180 eager, each a few us of
work behind a launch. These kernels run the same stages (definitions of the float64
oracle :mod:`swishbench.kernels.numpy_runtime`) in 5 launches a frame, one program per
block of players (or of players x vertices, or of texels):

  inference  1 launch   ``infer``: a program per BLOCK_PLAYERS players: the features (quaternion
                        log, drama, clamp, standardise) in float32, then each dense layer as
                        tl.dot over (column chunk x row chunk) tiles, the activations held in
                        a per-program scratch in the runtime dtype (as the torch stage stores
                        them), IEEE float32 products (no TF32).
  deform     2 launches ``skin``: a program per (BLOCK_VERTS vertices, BLOCK_PLAYERS players):
                        forward kinematics of its players, PCA decode (a K-term FMA chain,
                        basis stored component-major so loads are contiguous), the five joint
                        transforms blended per vertex. ``normals``: the same tiles, the
                        area-weighted normals of the faces of each weld id from the padded
                        adjacency of the warp fused plan (zero-area padding), normalised.
  select     1 launch   ``select``: a program per BLOCK_PLAYERS players, keys in chunks:
                        |k|^2 - 2 w.k by tl.dot, running minimum, lowest index on ties.
  unpack     1 launch   ``unpack``: a program per (player, BLOCK_TEXELS texels): VQ decode and
                        the temporal blend, both channels a load.

Precision: features, products and sums in float32 for every runtime dtype (the torch
stages compute in the storage dtype); each result is stored in its buffer's dtype. So at
float16/bfloat16 these kernels are as accurate as or more than the torch stages.

This module imports triton and torch at its top; only the torch backend imports it, when a
runtime asks for the option. On a CPU it runs only under Triton's interpreter
(TRITON_INTERPRET=1, the tests), which executes each program with numpy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

# FMA contraction on, as Triton's default has been (3.9 warns that 3.10 turns it off): the
# tolerances were measured with it.
os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")

import triton  # noqa: E402
import triton.language as tl  # noqa: E402

from swishbench.kernels.numpy_fused_layout import padded_adjacency, padded_mlp  # noqa: E402

BLOCK_PLAYERS = 16  # players a program (tl.dot needs >= 16 rows)
# The player count only bounds the masks, so the kernels taking it are not specialised on it
# (do_not_specialize): Triton would otherwise compile each kernel again for a count of 1 and
# for a multiple of 16 (about 14 s a deform on an H100), in a sweep over players and in
# the CUDA tests (111 of them took 302 s there with the specialisation).
BLOCK_VERTS = 8  # vertices a deform program
# Warps a deform program: 4 elements of its (players x vertices) tile a thread. At 8 (16 x 64
# tiles on 4 warps) ptxas (sm_90a, Triton 3.9) gives skin 255 registers and spills; at 4,
# 128 registers and no spill (benchmarks/triton_check.py). Of the tiles 16 x 8, 16, 32, 64,
# the smallest was fastest at 93, 1024 and 16384 players on an H100
# (results/gpu-h100-2026-12-25/torch_triton_blocks.json); the option triton_tile picks another.
DEFORM_WARPS = 1
BLOCK_KEYS = 64  # keys a select chunk
BLOCK_N = 32  # output units a dense-layer chunk
BLOCK_TEXELS = 256  # texels an unpack program
ROW_CHUNK = tl.constexpr(32)  # inputs a dense-layer tl.dot (widths are powers of two >= 32)
MIN_NORMAL_LENGTH = 1e-30  # vertex normals: n / max(|n|, this), as the reference
SMALL_ANGLE = 1e-12  # quaternion log: |v| at or below this takes the limit 2 v
ACTIVATIONS = {"relu": 0, "elu": 1, "tanh": 2, "gelu": 3, "silu": 4}
TL_DTYPES = {torch.float32: tl.float32, torch.float16: tl.float16, torch.bfloat16: tl.bfloat16}


def _pow2(n: int, least: int = 16) -> int:
    return max(least, 1 << max(0, int(n) - 1).bit_length())


# ----------------------------------------------------------------------------- device helpers
@triton.jit
def _atan_unit(z):
    """atan(z) for z in [0, 1] (Cephes atanf: reduced to |x| <= tan(pi/8), ~1 ulp float32)."""
    big = z > 0.41421356237309503
    x = tl.where(big, (z - 1.0) / (z + 1.0), z)
    zz = x * x
    p = (((8.05374449538e-2 * zz - 1.38776856032e-1) * zz + 1.99777106478e-1) * zz - 3.33329491539e-1) * zz * x + x
    return tl.where(big, 0.7853981633974483 + p, p)


@triton.jit
def _atan2_quadrant(s, w):
    """atan2(s, w) for s, w >= 0 (a unit quaternion's vector length and scalar, w >= 0)."""
    swap = s > w
    num = tl.where(swap, w, s)
    den = tl.where(swap, s, w)
    a = _atan_unit(num / tl.where(den > 0.0, den, 1.0))
    return tl.where(swap, 1.5707963267948966 - a, a)


@triton.jit
def _activate(x, ACT: tl.constexpr):
    if ACT == 0:
        y = tl.maximum(x, 0.0)
    elif ACT == 1:
        y = tl.where(x > 0.0, x, tl.exp(tl.minimum(x, 0.0)) - 1.0)
    elif ACT == 2:
        y = 2.0 * tl.sigmoid(2.0 * x) - 1.0
    elif ACT == 3:
        y = 0.5 * x * (1.0 + tl.erf(x * 0.7071067811865476))
    else:
        y = x * tl.sigmoid(x)
    return y


@triton.jit
def _dense(src, dst, w, b, rows, rmask, scale, IN: tl.constexpr, OUT: tl.constexpr, OUT_VALID,
           BLOCK_P: tl.constexpr, BN: tl.constexpr, ACT: tl.constexpr, LAST: tl.constexpr):
    """dst[rows, :OUT_VALID] = act(src[rows, :IN] @ w (IN, OUT) + b), column chunk by column
    chunk (row chunks of ROW_CHUNK inputs); src/dst rows have IN/OUT columns (dst: OUT_VALID
    columns when LAST, the weights buffer), float32 products and sums, stored in dst's
    dtype. LAST: no activation, times ``scale``."""
    for n0 in tl.static_range(0, OUT, BN):
        cols = n0 + tl.arange(0, BN)
        acc = tl.zeros((BLOCK_P, BN), dtype=tl.float32)
        for k0 in tl.static_range(0, IN, ROW_CHUNK):
            ks = k0 + tl.arange(0, ROW_CHUNK)
            a = tl.load(src + rows[:, None] * IN + ks[None, :], mask=rmask[:, None], other=0.0).to(tl.float32)
            wt = tl.load(w + ks[:, None] * OUT + cols[None, :]).to(tl.float32)
            acc += tl.dot(a, wt, input_precision="ieee")
        acc += tl.load(b + cols).to(tl.float32)[None, :]
        if LAST:
            acc = acc * scale
            m = rmask[:, None] & (cols[None, :] < OUT_VALID)
            tl.store(dst + rows[:, None] * OUT_VALID + cols[None, :], acc.to(dst.dtype.element_ty), mask=m)
        else:
            acc = _activate(acc, ACT)
            tl.store(dst + rows[:, None] * OUT + cols[None, :], acc.to(dst.dtype.element_ty), mask=rmask[:, None])


# ----------------------------------------------------------------------------- 1 infer
@triton.jit(do_not_specialize=["players"])
def _infer_kernel(rot, fmin, fmax, fmean, fstd, w_in, b_in, w_hid, b_hid, w_out, b_out, scratch_a, scratch_b, out,
                  players, drama, scale, K, N_HID: tl.constexpr, H: tl.constexpr, KP: tl.constexpr,
                  BLOCK_P: tl.constexpr, BN: tl.constexpr, ACT: tl.constexpr):
    pid = tl.program_id(0)
    p = pid * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < players
    rows = p  # scratch rows: one a player (the scratch has the grid's rows)
    f = tl.arange(0, 16)  # features 3 j + c of joint j, component c; 12..15 padding
    fm = f < 12
    j = f // 3
    c = f % 3
    m2 = pm[:, None] & fm[None, :]
    base = rot + p[:, None] * 16 + j[None, :] * 4
    qw = tl.load(base, mask=m2, other=1.0).to(tl.float32)
    qx = tl.load(base + 1, mask=m2, other=0.0).to(tl.float32)
    qy = tl.load(base + 2, mask=m2, other=0.0).to(tl.float32)
    qz = tl.load(base + 3, mask=m2, other=0.0).to(tl.float32)
    qc = tl.load(base + 1 + c[None, :], mask=m2, other=0.0).to(tl.float32)
    flip = tl.where(qw < 0.0, -1.0, 1.0)  # the w >= 0 branch of the log
    s = tl.sqrt(qx * qx + qy * qy + qz * qz)
    angle = 2.0 * _atan2_quadrant(s, qw * flip)
    big = s > 1e-12
    k = tl.where(big, angle / tl.where(big, s, 1.0), 2.0)
    x = qc * flip * k * drama
    x = tl.minimum(tl.maximum(x, tl.load(fmin + f, mask=fm, other=0.0)[None, :]),
                   tl.load(fmax + f, mask=fm, other=0.0)[None, :])
    x = (x - tl.load(fmean + f, mask=fm, other=0.0)[None, :]) / tl.load(fstd + f, mask=fm, other=1.0)[None, :]
    x = tl.where(m2, x, 0.0)
    tl.store(scratch_a + rows[:, None] * H + f[None, :], x.to(scratch_a.dtype.element_ty), mask=pm[:, None])
    tl.debug_barrier()
    # The features sit in the first 16 columns of scratch A's rows of H: read with stride H.
    _dense_strided_in(scratch_a, scratch_b, w_in, b_in, rows, pm, H, BLOCK_P, BN, ACT)
    tl.debug_barrier()
    src = scratch_b
    dst = scratch_a
    for layer in range(N_HID):
        _dense(src, dst, w_hid + layer * H * H, b_hid + layer * H, rows, pm, 1.0, H, H, H, BLOCK_P, BN, ACT, False)
        tl.debug_barrier()
        src, dst = dst, src
    _dense(src, out, w_out, b_out, rows, pm, scale, H, KP, K, BLOCK_P, BN, ACT, True)


@triton.jit
def _dense_strided_in(src, dst, w, b, rows, rmask, H: tl.constexpr, BLOCK_P: tl.constexpr, BN: tl.constexpr,
                      ACT: tl.constexpr):
    """The first layer: 16 (padded) features in rows of H columns of ``src`` -> H units."""
    ks = tl.arange(0, 16)
    a = tl.load(src + rows[:, None] * H + ks[None, :], mask=rmask[:, None], other=0.0).to(tl.float32)
    for n0 in tl.static_range(0, H, BN):
        cols = n0 + tl.arange(0, BN)
        wt = tl.load(w + ks[:, None] * H + cols[None, :]).to(tl.float32)
        acc = tl.dot(a, wt, input_precision="ieee") + tl.load(b + cols).to(tl.float32)[None, :]
        acc = _activate(acc, ACT)
        tl.store(dst + rows[:, None] * H + cols[None, :], acc.to(dst.dtype.element_ty), mask=rmask[:, None])


# ----------------------------------------------------------------------------- 2 deform
@triton.jit
def _quat_matrix(q, p, pm, j):
    """Rows of the rotation matrix of joint j's unit quaternion, per player (float32)."""
    base = q + p * 16 + j * 4
    w = tl.load(base, mask=pm, other=1.0).to(tl.float32)
    x = tl.load(base + 1, mask=pm, other=0.0).to(tl.float32)
    y = tl.load(base + 2, mask=pm, other=0.0).to(tl.float32)
    z = tl.load(base + 3, mask=pm, other=0.0).to(tl.float32)
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
            2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
            2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


@triton.jit
def _chain(r0, r1, r2, r3, r4, r5, r6, r7, r8, l0, l1, l2, l3, l4, l5, l6, l7, l8):
    """world_rot @ local (row-major 3x3, per player)."""
    return (r0 * l0 + r1 * l3 + r2 * l6, r0 * l1 + r1 * l4 + r2 * l7, r0 * l2 + r1 * l5 + r2 * l8,
            r3 * l0 + r4 * l3 + r5 * l6, r3 * l1 + r4 * l4 + r5 * l7, r3 * l2 + r4 * l5 + r5 * l8,
            r6 * l0 + r7 * l3 + r8 * l6, r6 * l1 + r7 * l4 + r8 * l7, r6 * l2 + r7 * l5 + r8 * l8)


@triton.jit
def _skin_joint(px, py, pz, x, y, z, wj, r0, r1, r2, r3, r4, r5, r6, r7, r8, tx, ty, tz):
    """Add joint j's weighted transform of the local-frame points (x, y, z) to (px, py, pz)."""
    px += wj * (r0[:, None] * x + r1[:, None] * y + r2[:, None] * z + tx[:, None])
    py += wj * (r3[:, None] * x + r4[:, None] * y + r5[:, None] * z + ty[:, None])
    pz += wj * (r6[:, None] * x + r7[:, None] * y + r8[:, None] * z + tz[:, None])
    return px, py, pz


@triton.jit(do_not_specialize=["players"])
def _skin_kernel(weights, rot, basis, mean, rest, skin_w, heights, offsets, positions, players, n_verts,
                 cx, cy, cz, K: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_V: tl.constexpr):
    """offsets = mean + weights . basis; positions = blended LBS of rest + offsets (the
    local frame of the rest box centre c, added back when stored)."""
    v = tl.program_id(0) * BLOCK_V + tl.arange(0, BLOCK_V)
    p = tl.program_id(1) * BLOCK_P + tl.arange(0, BLOCK_P)
    vm = v < n_verts
    pm = p < players
    m = pm[:, None] & vm[None, :]
    ox = tl.zeros((BLOCK_P, BLOCK_V), dtype=tl.float32) + tl.load(mean + v, mask=vm, other=0.0)[None, :]
    oy = tl.zeros((BLOCK_P, BLOCK_V), dtype=tl.float32) + tl.load(mean + n_verts + v, mask=vm, other=0.0)[None, :]
    oz = tl.zeros((BLOCK_P, BLOCK_V), dtype=tl.float32) + tl.load(mean + 2 * n_verts + v, mask=vm, other=0.0)[None, :]
    for k in tl.static_range(K):
        wk = tl.load(weights + p * K + k, mask=pm, other=0.0).to(tl.float32)[:, None]
        row = basis + k * 3 * n_verts
        ox += wk * tl.load(row + v, mask=vm, other=0.0)[None, :]
        oy += wk * tl.load(row + n_verts + v, mask=vm, other=0.0)[None, :]
        oz += wk * tl.load(row + 2 * n_verts + v, mask=vm, other=0.0)[None, :]
    out = p[:, None] * (3 * n_verts) + 3 * v[None, :]
    odt = offsets.dtype.element_ty
    tl.store(offsets + out, ox.to(odt), mask=m)
    tl.store(offsets + out + 1, oy.to(odt), mask=m)
    tl.store(offsets + out + 2, oz.to(odt), mask=m)
    x = ox + tl.load(rest + v, mask=vm, other=0.0)[None, :]
    y = oy + tl.load(rest + n_verts + v, mask=vm, other=0.0)[None, :]
    z = oz + tl.load(rest + 2 * n_verts + v, mask=vm, other=0.0)[None, :]
    # Joint 0 (pelvis) is the identity; each further joint follows its parent's rotation.
    w0 = tl.load(skin_w + v * 5, mask=vm, other=0.0)[None, :]
    px = w0 * x
    py = w0 * y
    pz = w0 * z
    one = tl.full((BLOCK_P,), 1.0, tl.float32)
    zero = tl.zeros((BLOCK_P,), tl.float32)
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = one, zero, zero, zero, one, zero, zero, zero, one
    h_prev = tl.load(heights)
    wx, wy, wz = zero, zero + h_prev, zero  # the pelvis at rest, (0, h0, 0)
    for jt in tl.static_range(1, 5):
        h = tl.load(heights + jt)
        wx += r1 * (h - h_prev)
        wy += r4 * (h - h_prev)
        wz += r7 * (h - h_prev)
        l0, l1, l2, l3, l4, l5, l6, l7, l8 = _quat_matrix(rot, p, pm, jt - 1)
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = _chain(r0, r1, r2, r3, r4, r5, r6, r7, r8,
                                                    l0, l1, l2, l3, l4, l5, l6, l7, l8)
        # b' = R c + t - c with t = world_pos - R[:, 1] h
        tx = r0 * cx + r1 * cy + r2 * cz + wx - r1 * h - cx
        ty = r3 * cx + r4 * cy + r5 * cz + wy - r4 * h - cy
        tz = r6 * cx + r7 * cy + r8 * cz + wz - r7 * h - cz
        wj = tl.load(skin_w + v * 5 + jt, mask=vm, other=0.0)[None, :]
        px, py, pz = _skin_joint(px, py, pz, x, y, z, wj, r0, r1, r2, r3, r4, r5, r6, r7, r8, tx, ty, tz)
        h_prev = h
    pdt = positions.dtype.element_ty
    tl.store(positions + out, (px + cx).to(pdt), mask=m)
    tl.store(positions + out + 1, (py + cy).to(pdt), mask=m)
    tl.store(positions + out + 2, (pz + cz).to(pdt), mask=m)


@triton.jit
def _corner(positions, p, i, m, n_verts):
    at = positions + p[:, None] * (3 * n_verts) + 3 * i[None, :]
    return (tl.load(at, mask=m, other=0.0).to(tl.float32), tl.load(at + 1, mask=m, other=0.0).to(tl.float32),
            tl.load(at + 2, mask=m, other=0.0).to(tl.float32))


@triton.jit(do_not_specialize=["players"])
def _normals_kernel(positions, weld, adj, normals, players, n_verts, edge_scale,
                    MAXF: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_V: tl.constexpr):
    """Unit normal of (player, vertex): the summed area-weighted normals of the faces of its
    weld id (adj: MAXF corner triples an id, a face once per corner of that id, padded
    with (0, 0, 0), which adds exactly zero)."""
    v = tl.program_id(0) * BLOCK_V + tl.arange(0, BLOCK_V)
    p = tl.program_id(1) * BLOCK_P + tl.arange(0, BLOCK_P)
    vm = v < n_verts
    pm = p < players
    m = pm[:, None] & vm[None, :]
    u = tl.load(weld + v, mask=vm, other=0)
    nx = tl.zeros((BLOCK_P, BLOCK_V), dtype=tl.float32)
    ny = tl.zeros((BLOCK_P, BLOCK_V), dtype=tl.float32)
    nz = tl.zeros((BLOCK_P, BLOCK_V), dtype=tl.float32)
    for e in tl.static_range(MAXF):
        tri = adj + (u * MAXF + e) * 3
        ax, ay, az = _corner(positions, p, tl.load(tri, mask=vm, other=0), m, n_verts)
        bx, by, bz = _corner(positions, p, tl.load(tri + 1, mask=vm, other=0), m, n_verts)
        qx, qy, qz = _corner(positions, p, tl.load(tri + 2, mask=vm, other=0), m, n_verts)
        e1x, e1y, e1z = (bx - ax) * edge_scale, (by - ay) * edge_scale, (bz - az) * edge_scale
        e2x, e2y, e2z = (qx - ax) * edge_scale, (qy - ay) * edge_scale, (qz - az) * edge_scale
        nx += e1y * e2z - e1z * e2y
        ny += e1z * e2x - e1x * e2z
        nz += e1x * e2y - e1y * e2x
    inv = 1.0 / tl.maximum(tl.sqrt(nx * nx + ny * ny + nz * nz), 1e-30)
    out = normals + p[:, None] * (3 * n_verts) + 3 * v[None, :]
    ndt = normals.dtype.element_ty
    tl.store(out, (nx * inv).to(ndt), mask=m)
    tl.store(out + 1, (ny * inv).to(ndt), mask=m)
    tl.store(out + 2, (nz * inv).to(ndt), mask=m)


# ----------------------------------------------------------------------------- 3 select
@triton.jit(do_not_specialize=["players"])
def _select_kernel(weights, keys_t, keys_sq, index, players, n_keys, K, KP: tl.constexpr, BLOCK_P: tl.constexpr,
                   BLOCK_M: tl.constexpr):
    """index[p] = argmin_k |key_k|^2 - 2 w_p . key_k (|w_p|^2 is the same for every key),
    lowest index on ties."""
    p = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < players
    kk = tl.arange(0, KP)
    km = kk < K
    w = tl.load(weights + p[:, None] * K + kk[None, :], mask=pm[:, None] & km[None, :], other=0.0).to(tl.float32)
    best = tl.full((BLOCK_P,), float("inf"), tl.float32)
    best_i = tl.zeros((BLOCK_P,), tl.int32)
    for m0 in range(0, n_keys, BLOCK_M):
        mm = m0 + tl.arange(0, BLOCK_M)
        valid = mm < n_keys
        kt = tl.load(keys_t + kk[:, None] * n_keys + mm[None, :], mask=km[:, None] & valid[None, :], other=0.0)
        d = tl.load(keys_sq + mm, mask=valid, other=0.0)[None, :] - 2.0 * tl.dot(w, kt, input_precision="ieee")
        d = tl.where(valid[None, :], d, float("inf"))
        dmin = tl.min(d, axis=1)
        dmin_i = tl.min(tl.where(d == dmin[:, None], mm[None, :], 2147483647), axis=1)
        better = dmin < best
        best = tl.where(better, dmin, best)
        best_i = tl.where(better, dmin_i, best_i)
    tl.store(index + p, best_i.to(index.dtype.element_ty), mask=pm)


# ----------------------------------------------------------------------------- 4 unpack
@triton.jit
def _unpack_kernel(textures, index, vq, codebook, height, width, nby, nbx, decay, B: tl.constexpr,
                   BLOCK_T: tl.constexpr, BLEND: tl.constexpr):
    """textures[p] = (1 - decay) * VQ-decoded map index[p] + decay * textures[p]."""
    p = tl.program_id(1)
    t = tl.program_id(0) * BLOCK_T + tl.arange(0, BLOCK_T)
    tm = t < height * width
    y = t // width
    x = t % width
    k = tl.load(index + p)
    code = tl.load(vq + (k * nby + y // B) * nbx + x // B, mask=tm, other=0)
    ch = tl.arange(0, 2)
    m = tm[:, None]
    src = tl.load(codebook + (((code * B + y % B) * B + x % B) * 2)[:, None] + ch[None, :], mask=m, other=0.0)
    at = textures + (p * height * width + t)[:, None] * 2 + ch[None, :]
    if BLEND:
        src = (1.0 - decay) * src + decay * tl.load(at, mask=m, other=0.0).to(tl.float32)
    tl.store(at, src.to(textures.dtype.element_ty), mask=m)


# ----------------------------------------------------------------------------- host side
@dataclass
class TritonConstants:
    """A model's constants in the layouts of these kernels, on one device (uploaded once)."""

    dtype: torch.dtype
    # inference: zero-padded (in, out) matrices in the runtime dtype, normalisation in float32
    w_in: torch.Tensor  # (16, H)
    b_in: torch.Tensor  # (H,)
    w_hidden: torch.Tensor  # (max(1, L), H, H)
    b_hidden: torch.Tensor  # (max(1, L), H)
    w_out: torch.Tensor  # (H, KP)
    b_out: torch.Tensor  # (KP,)
    n_hidden: int
    hidden: int
    activation: int
    weight_scale: float
    feature_min: torch.Tensor
    feature_max: torch.Tensor
    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    # deform (float32), component-major: [c * N + v]
    basis: torch.Tensor  # (K, 3, N)
    mean: torch.Tensor  # (3, N)
    rest: torch.Tensor  # (3, N) rest - centre
    centre: tuple
    skin_weights: torch.Tensor  # (N, 5)
    heights: torch.Tensor  # (5,)
    weld: torch.Tensor  # (N,) int32
    adjacency: torch.Tensor  # (ids, MAXF, 3) int32
    edge_scale: float
    # select (float32 of the keys rounded to the runtime dtype)
    keys_t: torch.Tensor  # (K, m)
    keys_sq: torch.Tensor  # (m,)
    # unpack
    codebook: torch.Tensor  # (C, b, b, 2) float32 in [-1, 1]
    vq_indices: torch.Tensor  # (m, nby, nbx) int32
    map_shape: tuple
    block: int
    components: int
    # deform's tile: vertices a program (x BLOCK_PLAYERS players) and its warps
    block_verts: int = BLOCK_VERTS
    deform_warps: int = DEFORM_WARPS

    def groups(self) -> dict[str, list[torch.Tensor]]:
        return {"db": [self.codebook, self.vq_indices], "keys": [self.keys_t, self.keys_sq],
                "basis": [self.basis, self.mean],
                "mlp": [self.w_in, self.b_in, self.w_hidden, self.b_hidden, self.w_out, self.b_out,
                        self.feature_min, self.feature_max, self.feature_mean, self.feature_std],
                "mesh": [self.rest, self.skin_weights, self.heights, self.weld, self.adjacency]}


def deform_tile(text: str | None) -> tuple[int, int]:
    """(vertices, warps) of a deform program from "VERTS:WARPS" (None: the default)."""
    if text is None:
        return BLOCK_VERTS, DEFORM_WARPS
    try:
        verts, warps = (int(x) for x in str(text).split(":"))
    except ValueError:
        verts = warps = -1
    if verts not in (8, 16, 32, 64, 128) or warps not in (1, 2, 4, 8):
        raise ValueError(f"triton deform tile {text!r}: expected VERTS:WARPS with VERTS in 8, 16, 32, 64, 128 and "
                         "WARPS in 1, 2, 4, 8 (e.g. '16:2')")
    return verts, warps


def upload(model, device, dtype: torch.dtype, centre: np.ndarray, edge_scale: float,
           tile: tuple[int, int] = (BLOCK_VERTS, DEFORM_WARPS)) -> TritonConstants:
    """The constants of ``model`` for these kernels; ``centre`` and ``edge_scale`` are the
    torch stages' (torch_runtime.upload), so both paths deform in the same local frame;
    ``tile``: deform's (vertices, warps) a program (:func:`deform_tile`)."""
    weights = model.net_weights
    if len(weights) < 2:
        raise ValueError(f"the triton inference kernel needs at least one hidden layer; this SwishNet has "
                         f"{len(weights) - 1}")
    hidden = _pow2(max(W.shape[0] for W in weights[:-1]), least=BLOCK_N)
    k = weights[-1].shape[0]
    kp = _pow2(k, least=BLOCK_N)
    w_in, b_in, w_hidden, b_hidden, n_hidden, w_out, b_out = padded_mlp(model, hidden)
    w_out = np.pad(w_out, ((0, 0), (0, kp - k)))  # output units padded to the column chunks
    b_out = np.pad(b_out[0], (0, kp - k))

    def put(a, dt=torch.float32):
        return torch.as_tensor(np.ascontiguousarray(a)).to(device=device, dtype=dt)

    rest = np.asarray(model.rest, dtype=np.float64)
    n = len(rest)
    basis = np.asarray(model.pca_basis, dtype=np.float64).reshape(k, n, 3).transpose(0, 2, 1)
    keys = torch.as_tensor(np.asarray(model.db_keys, dtype=np.float64)).to(dtype).to(torch.float32)
    h, w = model.map_shape
    return TritonConstants(
        dtype=dtype, w_in=put(w_in, dtype), b_in=put(b_in[0], dtype), w_hidden=put(w_hidden, dtype),
        b_hidden=put(b_hidden, dtype), w_out=put(w_out, dtype), b_out=put(b_out, dtype), n_hidden=n_hidden,
        hidden=hidden, activation=ACTIVATIONS[str(model.activation)], weight_scale=float(model.weight_scale),
        feature_min=put(model.feature_min), feature_max=put(model.feature_max),
        feature_mean=put(model.feature_mean), feature_std=put(model.feature_std),
        basis=put(basis), mean=put(np.asarray(model.pca_mean, dtype=np.float64).reshape(n, 3).T),
        rest=put((rest - centre).T), centre=tuple(float(x) for x in centre), skin_weights=put(model.skin_weights),
        heights=put(model.joint_heights), weld=put(model.weld, torch.int32),
        adjacency=put(padded_adjacency(model.faces, model.weld), torch.int32), edge_scale=float(edge_scale),
        keys_t=keys.t().contiguous().to(device), keys_sq=(keys * keys).sum(dim=1).to(device),
        codebook=put(np.asarray(model.vq_codebook, dtype=np.float64) / 127.5 - 1.0),
        vq_indices=put(np.asarray(model.vq_indices, dtype=np.int64), torch.int32),
        map_shape=(int(h), int(w)), block=int(model.vq_codebook.shape[1]), components=k,
        block_verts=int(tile[0]), deform_warps=int(tile[1]),
    )


def inference_scratch(c: TritonConstants, players: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The two activation buffers (ping-pong) of the inference kernel: a row a player of
    the grid, ``hidden`` columns, runtime dtype."""
    rows = triton.cdiv(max(players, 1), BLOCK_PLAYERS) * BLOCK_PLAYERS
    return tuple(torch.empty((rows, c.hidden), dtype=c.dtype, device=device) for _ in range(2))


def inference(weights, rotations, c: TritonConstants, drama: float, scratch) -> None:
    """rotations (P, 4, 4) -> weights (P, K), in place."""
    p = weights.shape[0]
    if p == 0:
        return
    _infer_kernel[(triton.cdiv(p, BLOCK_PLAYERS),)](
        rotations, c.feature_min, c.feature_max, c.feature_mean, c.feature_std, c.w_in, c.b_in, c.w_hidden,
        c.b_hidden, c.w_out, c.b_out, scratch[0], scratch[1], weights, p, float(drama), c.weight_scale,
        c.components, N_HID=c.n_hidden, H=c.hidden, KP=int(c.w_out.shape[1]), BLOCK_P=BLOCK_PLAYERS, BN=BLOCK_N,
        ACT=c.activation)


def deform(offsets, positions, normals, weights, rotations, c: TritonConstants) -> None:
    """weights (P, K), rotations (P, 4, 4) -> offsets, positions, normals (P, N, 3), in place."""
    p, n = positions.shape[0], positions.shape[1]
    if p == 0:
        return
    grid = (triton.cdiv(n, c.block_verts), triton.cdiv(p, BLOCK_PLAYERS))
    cx, cy, cz = c.centre
    _skin_kernel[grid](weights, rotations, c.basis, c.mean, c.rest, c.skin_weights, c.heights, offsets, positions,
                       p, n, cx, cy, cz, K=c.components, BLOCK_P=BLOCK_PLAYERS, BLOCK_V=c.block_verts,
                       num_warps=c.deform_warps)
    _normals_kernel[grid](positions, c.weld, c.adjacency, normals, p, n, c.edge_scale,
                          MAXF=int(c.adjacency.shape[1]), BLOCK_P=BLOCK_PLAYERS, BLOCK_V=c.block_verts,
                          num_warps=c.deform_warps)


def select(index, weights, c: TritonConstants) -> None:
    """weights (P, K) -> index (P,) of the nearest key, in place."""
    p = index.shape[0]
    if p == 0:
        return
    _select_kernel[(triton.cdiv(p, BLOCK_PLAYERS),)](
        weights, c.keys_t, c.keys_sq, index, p, int(c.keys_t.shape[1]), c.components,
        KP=_pow2(c.components), BLOCK_P=BLOCK_PLAYERS, BLOCK_M=BLOCK_KEYS)


def unpack(textures, index, c: TritonConstants, decay: float) -> None:
    """VQ-decode each player's map and blend it into textures (P, H, W, 2), in place."""
    p = textures.shape[0]
    if p == 0:
        return
    h, w = c.map_shape
    nby, nbx = c.vq_indices.shape[1:]
    _unpack_kernel[(triton.cdiv(h * w, BLOCK_TEXELS), p)](
        textures, index, c.vq_indices, c.codebook, h, w, int(nby), int(nbx), float(decay), B=c.block,
        BLOCK_T=BLOCK_TEXELS, BLEND=decay != 0.0)


__all__ = ["TritonConstants", "upload", "inference_scratch", "inference", "deform", "select", "unpack"]
