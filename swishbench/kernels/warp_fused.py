###########################################################################
# Swish runtime frame in NVIDIA Warp: the fused launch plan
#
# The runtime frame of :mod:`swishbench.kernels.warp_runtime` (13 launches: features,
# one tiled GEMM per dense layer, PCA decode, forward kinematics, skinning, zeroing,
# face normals with atomics, vertex normals, key distances, nearest key, unpack) is
# launch-bound on a GPU: on an H100, one CUDA graph of 13 launches takes ~94 us at 93
# players, ~7 us a launch, while the work would take a few us. This plan runs the
# same stages (same definitions as the float64 oracle
# :mod:`swishbench.kernels.runtime_numpy`) in 4 launches a frame:
#
#   1 infer          inference  one block of MLP_PLAYERS players: features of the
#                               (dramatised) pose computed by the threads into a
#                               shared tile, then every dense layer as
#                               wp.tile_matmul on shared weight tiles (a whole layer
#                               a load when it fits in MLP_CHUNK_BYTES), the hidden
#                               activations kept in shared tiles, PCA weights stored.
#   2 skin           deform     one block of DEFORM_PLAYERS x DEFORM_VERTS: PCA decode
#                               of the block as one tile GEMM (basis chunk read once
#                               for DEFORM_PLAYERS players), forward kinematics of the
#                               block's players into a shared tile (one thread per
#                               (player, joint)), then blended LBS per (player,
#                               vertex); writes offsets and positions.
#   3 normals        deform     one thread per (player, vertex): gathers the area-
#                               weighted face normals of its weld id from a CSR
#                               adjacency built on the host; no atomics, no zeroing
#                               launch, bit-identical normals on both sides of a seam.
#   4 select_unpack  select     one block per (player, chunk of TEXELS_PER_BLOCK
#                               texels): nearest key (one thread per key, then two
#                               block reductions: min distance, then lowest index at
#                               that distance) and the VQ decode + temporal blend of
#                               the chunk. Every chunk recomputes its player's select
#                               (128 x 32 FMAs: ~1/8 of the chunk's unpack work), so
#                               no launch boundary is needed between select and unpack.
#
# Stage by stage (:attr:`FusedPlan.stages`, each stage timeable alone) select and
# unpack are the same kernel in one mode each (select: one block per player writes
# the index; unpack: reads it); :attr:`FusedPlan.frame` merges them into launch 4,
# owned by the "select" stage ("unpack" is empty in the frame).
#
# Design figures (1025-vertex mesh, 1920 faces, K = 32, MLP 12-128-128-32 elu, 128 keys,
# 64 x 64 x 2 maps, 4 x 4 VQ blocks; float32; tile kernels run THREADS = 128 a block):
#
#   launch         blocks (threads) at P = 93 | 1024 | 16384      DRAM bytes at 93 (16384)   FLOPs at 93
#   infer          6 (768) | 64 (8192) | 1024 (131k)              0.1 MB (3 MB); weights     4.1 M
#                                                                 88 KB/block from L2
#   skin           198 (25k) | 2112 (270k) | 33.8k (4.3 M)        2.7 MB (407 MB); basis     30 M
#                                                                 12 KB/block from L2
#   normals        P x N threads: 95k | 1.05 M | 16.8 M           2.4 MB (403 MB)            11 M
#   select_unpack  P x 4 = 372 (48k) | 4096 (524k) | 65.5k (8.4 M)  6.1 MB (1074 MB); keys   7.6 M
#                                                                 16 KB/block from L1/L2
#
# A frame moves ~11 MB at 93 players (~4 us at 3 TB/s) and ~1.9 GB at 16384 (~0.63 ms,
# bandwidth-bound: offsets/positions/normals 36 KB and texture read + write 64 KB per
# player; the decode's basis (394 KB) is read from L2 once per DEFORM_PLAYERS players and
# vertex chunk, so its traffic is amortised over players). At 93 players the frame is
# latency-bound: expected on an H100 in a CUDA graph, ~2 us of launch cost a kernel plus
# infer ~4-6 us (a serial chain of 3 dense layers, each a shared-tile weight load and a
# GEMM, on 6 SMs), skin ~2-3 us, normals ~2 us, select_unpack ~2-3 us: ~15-20 us a frame
# against 94 us for the 13 launches (an estimate: not yet measured on a GPU). skin ->
# normals and select_unpack only depend on infer: :meth:`FusedPlan.run_frame_forked`
# captures them on two streams, so that they overlap.
#
# Shared memory a block (sm_90 compile metadata, Warp 1.19.0): infer 111 KB (float32,
# whole-layer weight tiles), 66 KB (float16), 99 KB (float64, 32-row weight chunks);
# skin 24 / 16 / 47 KB; select_unpack and normals ~0. On Warp's CPU device (one thread)
# the plan is slower than the 13 launches (93 players, 1k mesh, float32: 23 ms against
# 14 ms a frame: select is recomputed per texel chunk and the tile GEMMs run scalar):
# it is a CUDA plan.
#
# Kernels are built per runtime dtype and padded MLP/PCA widths by :func:`fused_kernels`
# (closures over the storage dtype S and the compute dtype C: float16 buffers compute in
# float32), one Warp module per build. Tile kernels run blocks of THREADS threads on
# CUDA; on Warp's CPU device a block is one thread unless wp.config.enable_cpu_blocks is
# set (the tests use both, so the cooperative loops are checked with many lanes too).
# Importing this module imports warp; only the warp backend imports it.
###########################################################################

import time
from types import SimpleNamespace

import numpy as np
import warp as wp

from swishbench.kernels.warp_runtime import ACTIVATIONS, DTYPES, N_SPINE, rotation_helpers, texel_unpacker

N_FEATURES = 3 * N_SPINE  # SwishNet inputs: a rotation vector per spine joint
MIN_NORMAL_LENGTH = 1e-30  # vertex normals: n / max(|n|, this)

THREADS = 128  # threads a block on CUDA, every launch of the plan
FEATURES_PAD = 16  # first layer's inputs, zero-padded
MLP_PLAYERS = 16  # players a block of the inference kernel
MLP_ALIGN = 32  # hidden widths are padded to a multiple of this
MLP_CHUNK_BYTES = 64 * 1024  # a layer's weights load as one shared tile up to this, else MLP_ALIGN rows a load
K_ALIGN = 16  # PCA width padded to a multiple of this (zero weights, zero basis rows)
DEFORM_PLAYERS = 16  # players a block of the skinning kernel: basis reads amortised over them
DEFORM_VERTS = 32  # vertices a block of the skinning kernel
DEFORM_COLS = 3 * DEFORM_VERTS  # offset floats a block of the skinning kernel
TEXELS_PER_BLOCK = 1024  # texels a block of the select/unpack kernel

SELECT = 1  # select_unpack modes (bits)
UNPACK = 2

_KERNELS = {}


def _round_up(n, multiple):
    return -(-int(n) // multiple) * multiple


def module_name(dtype, hidden, components, rows, chunk):
    return f"swishbench_warp_fused_{dtype}_h{hidden}_k{components}_r{rows}_c{chunk}"


def default_chunk(dtype, hidden):
    """Weight rows a tile load of the inference kernel: a whole hidden layer when it fits
    in MLP_CHUNK_BYTES (one load, one GEMM a layer), else MLP_ALIGN rows."""
    itemsize = {"float64": 8, "float32": 4, "float16": 2}[dtype]
    return hidden if hidden * hidden * itemsize <= MLP_CHUNK_BYTES else MLP_ALIGN


def fused_kernels(dtype, hidden, components, rows=MLP_PLAYERS, chunk=None):
    """The fused kernels of one storage dtype, padded hidden width, padded PCA width,
    players a block of the inference kernel and weight rows a tile load (default
    :func:`default_chunk`), built once per process. ``hidden`` must be a multiple of ``chunk``."""
    chunk = int(chunk or default_chunk(dtype, hidden))
    if hidden % chunk:
        raise ValueError(f"warp fused plan: hidden width {hidden} is not a multiple of the weight chunk {chunk}")
    key = (dtype, int(hidden), int(components), int(rows), chunk)
    if key not in _KERNELS:
        _KERNELS[key] = _build(*key)
    return _KERNELS[key]


def _build(dtype, HIDDEN, KPAD, ROWS, CHUNK):
    S, C = DTYPES[dtype]
    module = module_name(dtype, HIDDEN, KPAD, ROWS, CHUNK)
    h = rotation_helpers(C, module)
    V3 = h.V3
    load_quat, quat_log, quat_matrix, activate = h.load_quat, h.quat_log, h.quat_matrix, h.activate
    M34 = wp.types.matrix(shape=(3, 4), dtype=C)  # skinning transform [R | t]

    # ------------------------------------------------------------------ helpers
    @wp.func(module=module)
    def joint_features(
        rot: wp.array3d(dtype=C),
        p: int,
        j: int,
        drama: C,
        use_drama: int,
        f_min: wp.array(dtype=C),
        f_max: wp.array(dtype=C),
        f_mean: wp.array(dtype=C),
        f_std: wp.array(dtype=C),
    ):
        """Joint j's 3 network inputs: its rotation vector times the drama factor (never
        re-wrapped through a quaternion: runtime_numpy.features), clamped to the training
        range, normalised."""
        f = quat_log(load_quat(rot, p, j))
        if use_drama != 0:
            f = f * drama
        out = V3()
        for c in range(3):
            k = 3 * j + c
            v = wp.min(wp.max(f[c], f_min[k]), f_max[k])
            out[c] = (v - f_mean[k]) / f_std[k]
        return out

    @wp.func(module=module)
    def joint_transform(rot: wp.array3d(dtype=C), heights: wp.array(dtype=C), p: int, joint: int):
        """Skinning transform [R | t] (rest -> posed) of joint ``joint`` (1..4) of player p:
        forward kinematics of the chain up to it (at most 4 steps; recomputed per joint so
        that every (player, joint) is one independent thread)."""
        zero = C(0.0)
        rot_w = wp.identity(n=3, dtype=C)
        pos = V3(zero, heights[0], zero)
        for j in range(1, joint + 1):
            # The joint follows its parent's rotation; its own rotation applies below it.
            pos = pos + rot_w @ V3(zero, heights[j] - heights[j - 1], zero)
            rot_w = rot_w @ quat_matrix(load_quat(rot, p, j - 1))
        t = pos - rot_w @ V3(zero, heights[joint], zero)
        return M34(
            rot_w[0, 0], rot_w[0, 1], rot_w[0, 2], t[0],
            rot_w[1, 0], rot_w[1, 1], rot_w[1, 2], t[1],
            rot_w[2, 0], rot_w[2, 1], rot_w[2, 2], t[2],
        )  # fmt: skip

    @wp.func(module=module)
    def key_distance(w: wp.array2d(dtype=S), keys_t: wp.array2d(dtype=C), p: int, m: int):
        """Squared distance of player p's weights to key m (keys stored (K, keys): a warp's
        lanes, one key each, read consecutive addresses)."""
        d = C(0.0)
        for k in range(keys_t.shape[0]):
            diff = C(w[p, k]) - keys_t[k, m]
            d += diff * diff
        return d

    # ------------------------------------------------------------------ 1 infer
    @wp.kernel(enable_backward=False, module=module)
    def infer(
        rot: wp.array3d(dtype=C),
        drama: C,
        use_drama: int,
        f_min: wp.array(dtype=C),
        f_max: wp.array(dtype=C),
        f_mean: wp.array(dtype=C),
        f_std: wp.array(dtype=C),
        w_in: wp.array2d(dtype=S),
        b_in: wp.array2d(dtype=C),
        w_hidden: wp.array2d(dtype=S),
        b_hidden: wp.array2d(dtype=C),
        n_hidden: int,
        w_out: wp.array2d(dtype=S),
        b_out: wp.array2d(dtype=C),
        code: int,
        scale: C,
        weights: wp.array2d(dtype=S),
        players: int,
    ):
        """PCA weights of ROWS players: features, every dense layer, weight_scale.

        Weights are (in, out), zero-padded: w_in (FEATURES_PAD, HIDDEN), w_hidden
        (n_hidden * HIDDEN, HIDDEN) stacked, w_out (HIDDEN, KPAD); biases (rows, width)."""
        blk, lane = wp.tid()
        threads = wp.block_dim()
        base = blk * ROWS
        z = wp.tile_zeros(shape=(ROWS, FEATURES_PAD), dtype=C, storage="shared")
        for step in range((ROWS * N_SPINE + threads - 1) // threads):
            item = step * threads + lane
            row = item // N_SPINE
            j = item % N_SPINE
            ok = item < ROWS * N_SPINE and base + row < players
            f = V3()
            if ok:
                f = joint_features(rot, base + row, j, drama, use_drama, f_min, f_max, f_mean, f_std)
            for c in range(3):
                wp.tile_scatter_masked(z, row, 3 * j + c, f[c], ok)

        # Weights load straight into shared tiles in their storage dtype (tile_matmul takes
        # operands of any float dtype and accumulates in the output's); the chunk loops run
        # over a runtime bound so that they are not unrolled: one shared chunk is reused.
        # A tile variable reassigned in a loop must keep its shape, hence a name per layer.
        chunks = w_hidden.shape[1] // CHUNK
        h = wp.tile_zeros(shape=(ROWS, HIDDEN), dtype=C, storage="shared")
        acc = wp.tile_zeros(shape=(ROWS, HIDDEN), dtype=C, storage="shared")
        w1 = wp.tile_load(w_in, shape=(FEATURES_PAD, HIDDEN), storage="shared")
        wp.tile_matmul(z, w1, acc)
        bias1 = wp.tile_load(b_in, shape=(1, HIDDEN), storage="shared")
        wp.tile_assign(h, wp.tile_map(activate, acc + wp.tile_broadcast(bias1, shape=(ROWS, HIDDEN)), code))

        for layer in range(n_hidden):
            for kc in range(chunks):
                ah = wp.tile_view(h, offset=(0, kc * CHUNK), shape=(ROWS, CHUNK))
                wh = wp.tile_load(w_hidden, shape=(CHUNK, HIDDEN), offset=(layer * HIDDEN + kc * CHUNK, 0),
                                  storage="shared")
                wp.tile_matmul(ah, wh, acc, beta=wp.where(kc == 0, C(0.0), C(1.0)))
            biash = wp.tile_load(b_hidden, shape=(1, HIDDEN), offset=(layer, 0), storage="shared")
            wp.tile_assign(h, wp.tile_map(activate, acc + wp.tile_broadcast(biash, shape=(ROWS, HIDDEN)), code))

        out = wp.tile_zeros(shape=(ROWS, KPAD), dtype=C, storage="shared")
        for kc in range(chunks):
            ao = wp.tile_view(h, offset=(0, kc * CHUNK), shape=(ROWS, CHUNK))
            wo = wp.tile_load(w_out, shape=(CHUNK, KPAD), offset=(kc * CHUNK, 0), storage="shared")
            wp.tile_matmul(ao, wo, out)
        biaso = wp.tile_load(b_out, shape=(1, KPAD), storage="shared")
        result = (out + wp.tile_broadcast(biaso, shape=(ROWS, KPAD))) * scale
        wp.tile_store(weights, wp.tile_astype(result, dtype=S), offset=(base, 0))

    # ------------------------------------------------------------------ 2 skin
    @wp.kernel(enable_backward=False, module=module)
    def skin(
        weights: wp.array2d(dtype=S),
        rot: wp.array3d(dtype=C),
        basis: wp.array2d(dtype=S),
        mean: wp.array(dtype=C),
        heights: wp.array(dtype=C),
        rest: wp.array2d(dtype=C),
        skin_weights: wp.array2d(dtype=C),
        offsets: wp.array3d(dtype=S),
        positions: wp.array3d(dtype=C),
        players_fast: int,
    ):
        """Decode + forward kinematics + blended LBS of DEFORM_PLAYERS x DEFORM_VERTS.

        offsets = mean + weights @ basis (one tile GEMM: the basis chunk (KPAD,
        3 DEFORM_VERTS) is read once for the block's players); positions = (sum_j
        w_vj [R_j | t_j]) (rest + offset); rotations and positions are stored in the
        compute precision (backends.base.WIDE_BUFFERS), the normals read them as written.
        ``players_fast``: the grid is (vertex chunks, player chunks), so that consecutive
        blocks share a basis chunk (L1/L2 hits); else (player chunks, vertex chunks)."""
        g0, g1, lane = wp.tid()
        bp = g0
        bv = g1
        if players_fast != 0:
            bp = g1
            bv = g0
        threads = wp.block_dim()
        players = positions.shape[0]
        n_vert = positions.shape[1]
        p0 = bp * DEFORM_PLAYERS
        v0 = bv * DEFORM_VERTS

        fk = wp.tile_zeros(shape=(DEFORM_PLAYERS, N_SPINE), dtype=M34, storage="shared")
        for step in range((DEFORM_PLAYERS * N_SPINE + threads - 1) // threads):
            item = step * threads + lane
            row = item // N_SPINE
            j = item % N_SPINE
            ok = item < DEFORM_PLAYERS * N_SPINE and p0 + row < players
            T = M34()
            if ok:
                T = joint_transform(rot, heights, p0 + row, j + 1)
            wp.tile_scatter_masked(fk, row, j, T, ok)

        w = wp.tile_load(weights, shape=(DEFORM_PLAYERS, KPAD), offset=(p0, 0), storage="shared")
        b = wp.tile_load(basis, shape=(KPAD, DEFORM_COLS), offset=(0, 3 * v0), storage="shared")
        off = wp.tile_zeros(shape=(DEFORM_PLAYERS, DEFORM_COLS), dtype=C, storage="shared")
        wp.tile_matmul(w, b, off)  # storage-dtype operands, compute-dtype accumulation

        # Lanes run along vertices: a warp is one player, so its reads of fk broadcast.
        for step in range((DEFORM_PLAYERS * DEFORM_VERTS + threads - 1) // threads):
            item = step * threads + lane
            row = item // DEFORM_VERTS
            col = item % DEFORM_VERTS
            p = p0 + row
            v = v0 + col
            if item < DEFORM_PLAYERS * DEFORM_VERTS and p < players and v < n_vert:
                w0 = skin_weights[v, 0]  # pelvis: the identity
                T = M34(w0, C(0.0), C(0.0), C(0.0), C(0.0), w0, C(0.0), C(0.0), C(0.0), C(0.0), w0, C(0.0))
                for j in range(N_SPINE):
                    T = T + skin_weights[v, j + 1] * wp.tile_extract(fk, row, j)
                x = V3()
                for c in range(3):
                    o = mean[3 * v + c] + wp.tile_extract(off, row, 3 * col + c)
                    offsets[p, v, c] = S(o)
                    x[c] = rest[v, c] + o
                for c in range(3):
                    positions[p, v, c] = ((T[c, 0] * x[0] + T[c, 1] * x[1]) + T[c, 2] * x[2]) + T[c, 3]

    # ------------------------------------------------------------------ 3 normals
    @wp.kernel(enable_backward=False, module=module)
    def normals(
        positions: wp.array3d(dtype=C),
        weld: wp.array(dtype=wp.int32),
        adj_start: wp.array(dtype=wp.int32),
        adj_faces: wp.array2d(dtype=wp.int32),
        out: wp.array3d(dtype=S),
    ):
        """Unit vertex normal of (player, vertex): the sum of the area-weighted normals of
        the faces of its weld id (CSR: adj_faces[adj_start[u]:adj_start[u + 1]] holds
        their corners, a face once per corner of that id, as the reference)."""
        p, v = wp.tid()
        u = weld[v]
        n = V3()
        for e in range(adj_start[u], adj_start[u + 1]):
            i0 = adj_faces[e, 0]
            i1 = adj_faces[e, 1]
            i2 = adj_faces[e, 2]
            a = V3(positions[p, i0, 0], positions[p, i0, 1], positions[p, i0, 2])
            e1 = V3(positions[p, i1, 0], positions[p, i1, 1], positions[p, i1, 2]) - a
            e2 = V3(positions[p, i2, 0], positions[p, i2, 1], positions[p, i2, 2]) - a
            n = n + wp.cross(e1, e2)
        length = wp.max(wp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), C(MIN_NORMAL_LENGTH))
        for c in range(3):
            out[p, v, c] = S(n[c] / length)

    # ------------------------------------------------------------------ 4 select_unpack
    def select_unpack_kernel(T):
        """select_unpack for textures stored in T (S, or C where the temporal filter needs
        float32 texels: backends.base.filter_resolves)."""
        unpack_texel = texel_unpacker(C, T, module)

        @wp.kernel(enable_backward=False, module=module if T is S else "unique")
        def select_unpack(
            weights: wp.array2d(dtype=S),
            keys_t: wp.array2d(dtype=C),
            index: wp.array(dtype=wp.int32),
            mode: int,
            codebook: wp.array4d(dtype=wp.uint8),
            codes: wp.array(dtype=wp.uint8),
            code_bytes: int,
            n_maps: int,
            n_by: int,
            n_bx: int,
            textures: wp.array4d(dtype=T),
            decay: C,
        ):
            """Nearest key of player p (mode & SELECT; chunk 0 writes ``index``, else it is
            read) and VQ decode + temporal blend of texels [chunk, chunk + 1) *
            TEXELS_PER_BLOCK of its map, in place (mode & UNPACK; the per-stage plan's
            texel body, warp_runtime.texel_unpacker).

            Ties go to the lowest key index: each lane keeps its first best key (strict <),
            then the block takes the minimum distance and the lowest index at it. ``codes``
            are the block indices (maps, H/b, W/b) as raw little-endian bytes, ``code_bytes``
            (1 or 2) each."""
            p, chunk, lane = wp.tid()
            threads = wp.block_dim()
            n_keys = keys_t.shape[1]

            # Select (a loop of no keys when not selecting: the block reductions stay
            # unconditional, as every thread must reach them).
            best_d = C(wp.inf)
            best_m = n_keys
            if mode & SELECT != 0:
                for m in range(lane, n_keys, threads):
                    d = key_distance(weights, keys_t, p, m)
                    if d < best_d:
                        best_d = d
                        best_m = m
            d_min = wp.tile_extract(wp.tile_min(wp.tile(best_d)), 0)
            candidate = n_keys
            if best_d == d_min:
                candidate = best_m
            k = wp.tile_extract(wp.tile_min(wp.tile(candidate)), 0)
            if mode & SELECT != 0:
                if k >= n_keys:  # no finite distance (poisoned weights): a visible mark
                    k = -1
                if chunk == 0 and lane == 0:
                    index[p] = wp.int32(k)
            else:
                k = int(index[p])

            if mode & UNPACK != 0:
                height = textures.shape[1]
                width = textures.shape[2]
                for step in range((TEXELS_PER_BLOCK + threads - 1) // threads):
                    texel = chunk * TEXELS_PER_BLOCK + step * threads + lane
                    if step * threads + lane < TEXELS_PER_BLOCK and texel < height * width:
                        unpack_texel(textures, p, texel // width, texel % width, k, codebook, codes, code_bytes,
                                     n_maps, n_by, n_bx, decay)

        return select_unpack

    select_unpack = select_unpack_kernel(S)
    _wide = {}

    def select_unpack_for(texture_dtype):
        if texture_dtype is S:
            return select_unpack
        if "k" not in _wide:
            _wide["k"] = select_unpack_kernel(C)
        return _wide["k"]

    return SimpleNamespace(
        dtype=dtype, S=S, C=C, hidden=HIDDEN, components=KPAD, rows=ROWS, chunk=CHUNK, module=infer.module,
        infer=infer, skin=skin, normals=normals, select_unpack=select_unpack, select_unpack_for=select_unpack_for,
    )  # fmt: skip


# ----------------------------------------------------------------------------- host side
def weld_adjacency(faces, weld):
    """CSR of the faces around each weld id: ``start`` (ids + 1,), ``corners`` (nnz, 3).

    A face is listed once per corner whose weld id is u (so a face with two corners of
    one id counts twice, as the reference's incidence matrix does), in face order."""
    faces = np.asarray(faces, dtype=np.int64)
    weld = np.asarray(weld, dtype=np.int64)
    owner = weld[faces].ravel()  # weld id of each corner, face-major
    order = np.argsort(owner, kind="stable")
    start = np.zeros(int(weld.max()) + 2, dtype=np.int32)
    start[1:] = np.cumsum(np.bincount(owner, minlength=int(weld.max()) + 1))
    corners = faces[order // 3]
    return start, np.ascontiguousarray(corners, dtype=np.int32)


def padded_mlp(model, hidden, components):
    """SwishNet's layers as zero-padded (in, out) matrices and bias rows.

    Returns w_in (FEATURES_PAD, hidden), b_in (1, hidden), w_hidden (max(1, L-1) *
    hidden, hidden), b_hidden (max(1, L-1), hidden), n_hidden (L-1), w_out (hidden,
    components), b_out (1, components) for L hidden layers. Padded units have zero
    weights in and out, so they never change a result."""
    weights, biases = model.net_weights, model.net_biases
    n_hidden = len(weights) - 2
    w_in = np.zeros((FEATURES_PAD, hidden))
    w_in[: weights[0].shape[1], : weights[0].shape[0]] = weights[0].T
    b_in = np.zeros((1, hidden))
    b_in[0, : len(biases[0])] = biases[0]
    w_hidden = np.zeros((max(1, n_hidden) * hidden, hidden))
    b_hidden = np.zeros((max(1, n_hidden), hidden))
    for i in range(n_hidden):
        W = weights[i + 1]
        w_hidden[i * hidden : i * hidden + W.shape[1], : W.shape[0]] = W.T
        b_hidden[i, : len(biases[i + 1])] = biases[i + 1]
    w_out = np.zeros((hidden, components))
    w_out[: weights[-1].shape[1], : weights[-1].shape[0]] = weights[-1].T
    b_out = np.zeros((1, components))
    b_out[0, : len(biases[-1])] = biases[-1]
    return w_in, b_in, w_hidden, b_hidden, n_hidden, w_out, b_out


class FusedPlan:
    """The runtime frame as 4 recorded launches over a runtime's buffers.

    ``buffers`` are the runtime's per-player arrays (the contract's names, those
    ``layout.buffers()`` lists, storage dtype; ``index`` int32): ``rotations`` (P, 4, 4),
    ``weights`` (P, K), ``offsets``/``positions``/``normals`` (Pm, N, 3) [m], ``index``
    (Pn,), ``textures`` (Pn, H, W, 2). The plan uploads the model's constants in its own
    layouts (padded MLP, transposed keys, CSR adjacency) and, for float16, a float32
    positions workspace; :attr:`allocations` lists them (ALLOCATION_NAMES keys -> bytes),
    :attr:`per_player` says which of them are per-player (key -> players).

    :attr:`stages` maps each stage of the layout to its launch callables (each stage runs
    alone: select writes ``index``, unpack reads it); :attr:`frame` is the frame as
    (stage, launches) steps, where "select" owns the merged select + unpack launch and
    "unpack" has none when both run. ``drama`` must be validated by the caller.

    Tuning (defaults are the design's): ``block_dim`` threads a block (THREADS on CUDA, 1
    on CPU), ``mlp_players`` players a block of the inference kernel, ``mlp_chunk`` weight
    rows a tile load (:func:`default_chunk`), ``players_fast`` the skinning grid order.
    """

    def __init__(self, wp, device, dtype, model, layout, buffers, drama=1.0, decay=0.0, block_dim=None,
                 mlp_players=MLP_PLAYERS, mlp_chunk=None, players_fast=True):
        if dtype not in DTYPES:
            raise ValueError(f"warp fused plan: dtype '{dtype}' is not supported; dtypes: {', '.join(DTYPES)}")
        if model.activation not in ACTIVATIONS or model.activation == "linear":
            raise ValueError(f"unknown activation '{model.activation}'; choose elu, relu, gelu, tanh or silu")
        if len(model.net_weights) < 2 or model.net_weights[0].shape[1] != N_FEATURES:
            raise ValueError(f"warp fused plan: SwishNet needs {N_FEATURES} inputs and at least one hidden layer")
        self._wp, self.dev = wp, wp.get_device(device)
        self.model, self.layout, self.dtype = model, layout, dtype
        self.drama, self.decay = float(drama), float(decay)
        self.block_dim = int(block_dim or (THREADS if self.dev.is_cuda else 1))
        self.players_fast = bool(players_fast)
        hidden = _round_up(max(W.shape[0] for W in model.net_weights[:-1]), MLP_ALIGN)
        self.k = fused_kernels(dtype, hidden, _round_up(model.components, K_ALIGN), mlp_players, mlp_chunk)
        t0 = time.perf_counter()
        wp.load_module(self.k.module, device=self.dev, block_dim=self.block_dim)
        self.compile_seconds = time.perf_counter() - t0

        self.buffers = buffers
        self._loaded = set()
        self.allocations, self.per_player = {}, {}
        self._const = self._upload()
        self.stages = {stage: self._record(stage) for stage in layout.stages}
        self.frame = self._record_frame()

    # -- constants and workspace -------------------------------------------------------
    def _array(self, key, a, dtype):
        arr = self._wp.array(np.ascontiguousarray(a), dtype=dtype, device=self.dev)
        self.allocations[key] = self.allocations.get(key, 0) + arr.capacity
        return arr

    def _upload(self):
        m, lay, k = self.model, self.layout, self.k
        S, C = k.S, k.C
        c = {}
        if lay.runs("inference"):
            w_in, b_in, w_hid, b_hid, n_hidden, w_out, b_out = padded_mlp(m, k.hidden, k.components)
            c.update({name: self._array("mlp", a, S) for name, a in
                      (("w_in", w_in), ("w_hidden", w_hid), ("w_out", w_out))})
            c.update({name: self._array("mlp", a, C) for name, a in (("b_in", b_in), ("b_hidden", b_hid),
                                                                     ("b_out", b_out))})
            c.update({f"f_{name}": self._array("mlp", getattr(m, f"feature_{name}"), C)
                      for name in ("min", "max", "mean", "std")})
            c["n_hidden"] = n_hidden
        if lay.runs("deform"):
            c["basis"] = self._array("basis", m.pca_basis, S)
            c["mean"] = self._array("basis", m.pca_mean, C)
            start, corners = weld_adjacency(m.faces, m.weld)
            c.update(rest=self._array("mesh", m.rest, C), skin_weights=self._array("mesh", m.skin_weights, C),
                     heights=self._array("mesh", m.joint_heights, C),
                     weld=self._array("mesh", np.asarray(m.weld, dtype=np.int32), wp.int32),
                     adj_start=self._array("mesh", start, wp.int32), adj_faces=self._array("mesh", corners, wp.int32))
        if lay.runs("select"):
            c["keys_t"] = self._array("keys", np.asarray(m.db_keys).T, C)
        if lay.runs("unpack"):
            codes = np.ascontiguousarray(m.vq_indices)
            if codes.dtype.itemsize not in (1, 2):
                raise ValueError(f"warp fused plan: VQ indices must be uint8 or uint16, got {codes.dtype}")
            raw = codes.astype(codes.dtype.newbyteorder("<")).view(np.uint8).ravel()
            c["codebook"] = self._array("db", np.asarray(m.vq_codebook, dtype=np.uint8), wp.uint8)
            c["codes"] = self._array("db", raw, wp.uint8)
            c["code_shape"] = (codes.dtype.itemsize, *codes.shape)
        return c

    # -- recorded launches ---------------------------------------------------------------
    def _tiled(self, kernel, grid, inputs):
        return self._wp.launch_tiled(kernel, dim=grid, inputs=inputs, device=self.dev, block_dim=self.block_dim,
                                     record_cmd=True).launch

    def _plain(self, kernel, dim, inputs):
        return self._wp.launch(kernel, dim=dim, inputs=inputs, device=self.dev, block_dim=self.block_dim,
                               record_cmd=True).launch

    def _record(self, stage, mode=None):
        k, c, m, lay = self.k, self._const, self.model, self.layout
        b = self.buffers
        span = lay.span(stage)
        C = k.C
        if stage == "inference":
            p = lay.count(stage)
            return [self._tiled(k.infer, (-(-p // k.rows),), [
                b["rotations"], C(self.drama), int(self.drama != 1.0), c["f_min"], c["f_max"], c["f_mean"],
                c["f_std"], c["w_in"], c["b_in"], c["w_hidden"], c["b_hidden"], c["n_hidden"], c["w_out"],
                c["b_out"], ACTIVATIONS[m.activation], C(m.weight_scale), b["weights"], p])]
        if stage == "deform":
            p, n = lay.count(stage), len(m.rest)
            grid = (-(-p // DEFORM_PLAYERS), -(-n // DEFORM_VERTS))
            return [
                self._tiled(k.skin, grid[::-1] if self.players_fast else grid, [
                    b["weights"][span], b["rotations"][span], c["basis"], c["mean"], c["heights"], c["rest"],
                    c["skin_weights"], b["offsets"], b["positions"], int(self.players_fast)]),
                self._plain(k.normals, (p, n), [b["positions"], c["weld"], c["adj_start"], c["adj_faces"],
                                                 b["normals"]]),
            ]
        if stage in ("select", "unpack"):
            mode = mode or (SELECT if stage == "select" else UNPACK)
            p = lay.count(stage)
            h, w = m.map_shape
            chunks = -(-(h * w) // TEXELS_PER_BLOCK) if mode & UNPACK else 1
            code_bytes, n_maps, n_by, n_bx = c.get("code_shape", (1, 0, 0, 0))
            weights = b["weights"][span] if mode & SELECT else self._placeholder("weights", k.S, 2)
            keys_t = c["keys_t"] if mode & SELECT else self._placeholder("keys_t", C, 2)
            textures = b["textures"] if mode & UNPACK else self._placeholder("textures", k.S, 4)
            kernel = k.select_unpack_for(textures.dtype)
            if kernel is not k.select_unpack and kernel.module not in self._loaded:
                self._wp.load_module(kernel.module, device=self.dev, block_dim=self.block_dim)
                self._loaded.add(kernel.module)
            codebook = c["codebook"] if mode & UNPACK else self._placeholder("codebook", wp.uint8, 4)
            codes = c["codes"] if mode & UNPACK else self._placeholder("codes", wp.uint8, 1)
            return [self._tiled(kernel, (p, chunks), [
                weights, keys_t, b["index"], mode, codebook, codes, code_bytes, n_maps, n_by, n_bx, textures,
                C(self.decay)])]
        raise ValueError(f"warp fused plan: unknown stage '{stage}'")

    def _placeholder(self, name, dtype, ndim):
        """A one-element array for an argument a mode never reads (its stage may not have
        allocated the real one in a partial layout)."""
        key = f"_placeholder_{name}"
        if key not in self._const:
            self._const[key] = self._wp.zeros((1,) * ndim, dtype=dtype, device=self.dev)
        return self._const[key]

    def _record_frame(self):
        lay = self.layout
        if not (lay.runs("select") and lay.runs("unpack")):
            return [(stage, self.stages[stage]) for stage in lay.stages]
        merged = self._record("select", mode=SELECT | UNPACK)
        return [(stage, merged if stage == "select" else [] if stage == "unpack" else self.stages[stage])
                for stage in lay.stages]

    # -- running -------------------------------------------------------------------------
    def run(self, stage):
        """Launch one stage (as recorded in :attr:`stages`)."""
        for launch in self.stages[stage]:
            launch()

    def run_frame(self):
        """Launch the whole frame (:attr:`frame`: select and unpack merged)."""
        for _, launches in self.frame:
            for launch in launches:
                launch()

    def run_frame_forked(self, side):
        """The frame as its dependency graph, on CUDA: inference, then deform on the
        current stream beside select (+ unpack) on stream ``side``, joined before returning.
        Captured in a CUDA graph, the two branches overlap; the frame's critical path is
        then inference -> skin -> normals."""
        wp, steps = self._wp, dict(self.frame)
        main = wp.get_stream(self.dev)
        for launch in steps.get("inference", []):
            launch()
        side.wait_stream(main)
        with wp.ScopedStream(side, sync_enter=False):
            for stage in ("select", "unpack"):
                for launch in steps.get(stage, []):
                    launch()
        for launch in steps.get("deform", []):
            launch()
        main.wait_stream(side)

    def launches(self):
        """Launches a frame makes."""
        return sum(len(launches) for _, launches in self.frame)
