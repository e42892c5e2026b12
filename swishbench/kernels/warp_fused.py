###########################################################################
# Swish runtime frame in NVIDIA Warp: the fused launch plan
#
# The runtime frame of :mod:`swishbench.kernels.warp_runtime` (13 launches: features,
# one tiled GEMM per dense layer, PCA decode, forward kinematics, skinning, zeroing,
# face normals with atomics, vertex normals, key distances, nearest key, unpack) costs
# ~98 us a frame at 93 players on an H100. This plan runs the same stages (same
# definitions as the float64 oracle :mod:`swishbench.kernels.numpy_runtime`) in 5
# launches, written for latency: at 93 players a frame is a few us of work, and what
# costs is a thread waiting on a chain of dependent memory reads. So every kernel gives
# a thread one item, and every inner loop has a compile-time trip count and is unrolled
# (wp.static), so that a thread issues all of an item's loads before it needs the first:
#
#   1 infer    inference  one block of ``rows`` players (1 at <= MLP_ONE_ROW_PLAYERS players,
#                         else MLP_ROWS): features of the (dramatised) pose into a shared
#                         tile, then each dense layer with its weights read straight from
#                         global memory (L2-resident, coalesced across units) against the
#                         previous layer's activations in shared memory (ping-pong rows);
#                         each sum split in parts (HIDDEN_PARTS, OUT_PARTS), a lane a part
#                         (512 lanes a block on CUDA), so a lane's chain of reads is short,
#                         up to MLP_SPLIT_BLOCKS blocks; beyond, a lane a unit (128 lanes).
#   2 deform   deform     two launches. ``skin``: blocks of ``ppt`` x PLAYER_LANES players (ppt 1
#                         at <= DEFORM_PPT_PLAYERS, else DEFORM_PPT) x DEFORM_VERTS vertices,
#                         a lane a vertex: forward kinematics into a shared tile, PCA decode
#                         (a vertex's K x 3 basis values read once for its ppt players),
#                         blended LBS. ``normals``: a thread per (player, vertex), the
#                         area-weighted normals of the faces of its weld id, from a padded
#                         adjacency (MAXF corner triples an id, zero-area padding; the same
#                         normal on both sides of a seam).
#   3 select   select     one block per player, a lane per key: squared distances, then
#                         two block reductions (minimum, then lowest index at it).
#   4 unpack   unpack     one thread per UNPACK_TEXELS texels of a row: VQ decode + temporal
#                         blend, all reads before all writes.
#
# Stages run alone from :attr:`FusedPlan.stages`; :attr:`FusedPlan.frame` is the same
# launches in order, and :meth:`FusedPlan.run_frame_forked` puts select + unpack on a
# second stream beside skin + normals (both only depend on infer).
#
# Measured and dropped (H200, 2026-12-21, CUPTI, benchmarks/warp_fused_profile.py): deform
# as one launch, a block per ppt players keeping their positions in shared memory for the
# normals, was slower at every size: 20.2 against 16.0 us (skin 8.9 + normals 7.2) at 93
# players (93 blocks leave most SMs idle), 97.8 against 86.5 at 1024, 1410 against 1217 at
# 16384 (ppt 4; shared memory caps blocks an SM). Positions and corner triples padded to
# 16-byte vectors (one wide load each, Warp 1.20.1): skin quicker (wide stores: 37.2 against
# 41.3 us at 1024 players), normals slower (16-byte gathers: 8.2 against 7.2 us at 93, 63.6
# against 49.9 at 1024, 948 against 730 at 16384), the frame slower at every size but 93.
#
# History (H100, `swishbench run swish93.toml`, 93 players, 2026-12-21): the previous plan
# (4 launches: the MLP and the decode as wp.tile_matmul on cuBLASDx, select recomputed in
# every unpack block of 1024 texels, 8 texels a thread, CSR normals with a runtime-bound
# loop) took 66.6 us a frame (inference 24.6, deform 16.4, select 8.6, unpack 11.4 us alone)
# and 167 s to compile (cuBLASDx LTO): each thread walked a serial chain of L2 reads.
#
# Kernels are built per storage dtype and per compile-time size (hidden width and rows;
# K, players a thread and MAXF; K; the texture dtype) by the ``*_kernels`` functions, one
# small Warp module per build, so a process compiles only what its plans use. Tile
# kernels run blocks of THREADS threads on CUDA; on Warp's CPU device a block is one
# thread unless wp.config.enable_cpu_blocks is set (the tests use both, so the lane loops
# and barriers are checked with many lanes too). Importing this module imports warp; only
# the warp backend imports it.
###########################################################################

import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import warp as wp

from swishbench.kernels.numpy_fused_layout import FEATURES_PAD, MAXF_ALIGN, padded_adjacency, padded_mlp, weld_adjacency
from swishbench.kernels.numpy_fused_layout import round_up as _round_up
from swishbench.kernels.warp_runtime import ACTIVATIONS, DTYPES, N_SPINE, rotation_helpers, texel_decoder

N_FEATURES = 3 * N_SPINE  # SwishNet inputs: a rotation vector per spine joint
MIN_NORMAL_LENGTH = 1e-30  # vertex normals: n / max(|n|, this)

THREADS = 128  # threads a block on CUDA (the inference kernel: a lane per part of a sum, up to MAX_THREADS)
MAX_THREADS = 1024
HIDDEN_PARTS = 4  # inference: a hidden unit's sum in this many parts, on as many lanes
OUT_PARTS = 16  # inference: an output's sum in this many parts (HIDDEN is a multiple of MLP_ALIGN = 32)
MLP_SPLIT_BLOCKS = 528  # inference blocks up to which sums are split: one wave of 512-lane blocks on 132 SMs
MLP_ALIGN = 32  # hidden widths are padded to a multiple of this
MLP_ROWS = 8  # players a block of the inference kernel above MLP_ONE_ROW_PLAYERS
MLP_ONE_ROW_PLAYERS = 256  # up to this many players, one a block: more SMs, each reads the 88 KB of weights
PLAYER_LANES = 4  # player lanes a block of the skinning kernel
DEFORM_VERTS = 32  # vertices a block of the skinning kernel (PLAYER_LANES x DEFORM_VERTS = THREADS)
DEFORM_PPT_PLAYERS = 512  # above this many players, DEFORM_PPT players a thread: basis reads amortised
DEFORM_PPT = 4
PLAIN_THREADS = 256  # threads a block of the untiled launches (normals, unpack) on CUDA: half the blocks of 128
UNPACK_TEXELS = 4  # texels a thread of the unpack kernel, where the map's width is a multiple of it (else 1)

_KERNELS = {}




def mlp_rows(players):
    """Players a block of the inference kernel, by the players it runs."""
    return 1 if players <= MLP_ONE_ROW_PLAYERS else MLP_ROWS


def mlp_parts(players, rows):
    """Parts a hidden unit's sum of the inference kernel: HIDDEN_PARTS up to MLP_SPLIT_BLOCKS
    blocks, else 1 (H200, 2026-12-21: split, the kernel took 16.1 against 30.4 us at 128
    blocks (1024 players), 168 against 86 us at 2048 (16384 players))."""
    return HIDDEN_PARTS if -(-int(players) // int(rows)) <= MLP_SPLIT_BLOCKS else 1


def deform_ppt(players):
    """Players a thread of the skinning kernel, by the players it deforms."""
    return 1 if players <= DEFORM_PPT_PLAYERS else DEFORM_PPT


def _cached(key, build):
    if key not in _KERNELS:
        _KERNELS[key] = build(*key[1:])
    return _KERNELS[key]


def infer_kernels(dtype, hidden, components, rows, parts=HIDDEN_PARTS):
    """The inference kernel of one storage dtype, padded hidden width, K, rows a block and
    parts a hidden unit's sum (HIDDEN_PARTS, or 1: one lane a unit)."""
    return _cached(("infer", dtype, int(hidden), int(components), int(rows), int(parts)), _build_infer)


def deform_kernels(dtype, components, ppt, max_faces):
    """The deform kernels (skin, normals) of one storage dtype, K, players a thread and
    corner triples an id."""
    return _cached(("deform", dtype, int(components), int(ppt), int(max_faces)), _build_deform)


def select_kernels(dtype, components):
    """The select kernel of one storage dtype and K."""
    return _cached(("select", dtype, int(components)), _build_select)


def unpack_kernels(dtype, texture_dtype, texels):
    """The unpack kernel of one runtime dtype, writing textures stored in ``texture_dtype``
    (the storage dtype, or the compute dtype where the temporal filter needs it), ``texels``
    a thread."""
    return _cached(("unpack", dtype, texture_dtype, int(texels)), _build_unpack)


# ----------------------------------------------------------------------------- 1 infer
def _build_infer(dtype, HIDDEN, K, ROWS, HPARTS):
    S, C = DTYPES[dtype]
    module = f"swishbench_warp_fused_infer_{dtype}_h{HIDDEN}_k{K}_r{ROWS}_p{HPARTS}"
    OPARTS = HPARTS * OUT_PARTS // HIDDEN_PARTS  # an output's sum: 16 parts with 4 a hidden unit, 1 with 1
    h = rotation_helpers(C, module)
    V3 = h.V3
    VR = wp.types.vector(length=ROWS, dtype=C)
    ROWS2 = 2 * ROWS
    HPROWS = HPARTS * ROWS
    OPROWS = OPARTS * ROWS
    load_quat, quat_log, activate = h.load_quat, h.quat_log, h.activate

    @wp.func(module=module)
    def joint_features(rot: wp.array3d(dtype=C), p: int, j: int, drama: C, use_drama: int,
                       f_min: wp.array(dtype=C), f_max: wp.array(dtype=C), f_mean: wp.array(dtype=C),
                       f_std: wp.array(dtype=C)):  # fmt: skip
        """Joint j's 3 network inputs: its rotation vector times the drama factor (never
        re-wrapped through a quaternion: numpy_runtime.features), clamped to the training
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
        (n_hidden * HIDDEN, HIDDEN) stacked, w_out (HIDDEN, K); biases (rows, width).
        A sum runs over its inputs in parts, adds the parts in order, then the bias."""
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

        # Activations: rows [0, ROWS) and [ROWS, 2 ROWS) alternate as a layer's input and
        # output, so a layer never overwrites what another lane still reads.
        act = wp.tile_zeros(shape=(ROWS2, HIDDEN), dtype=C, storage="shared")
        for step in range((HIDDEN + threads - 1) // threads):
            u = step * threads + lane
            acc = VR()
            if u < HIDDEN:
                for i in range(wp.static(N_FEATURES)):
                    wi = C(w_in[i, u])
                    for r in range(wp.static(ROWS)):
                        acc[r] = acc[r] + wp.tile_extract(z, r, i) * wi
                for r in range(wp.static(ROWS)):
                    acc[r] = activate(acc[r] + b_in[0, u], code)
            for r in range(wp.static(ROWS)):
                wp.tile_scatter_masked(act, r, u, acc[r], u < HIDDEN)

        # Each sum is split in parts (HPARTS a hidden unit, OPARTS an output) on as
        # many lanes, so that a lane's chain of weight reads is short; a second pass adds
        # the parts in order, then the bias.
        hpart = wp.tile_zeros(shape=(HPROWS, HIDDEN), dtype=C, storage="shared")
        src = int(0)
        for layer in range(n_hidden):
            dst = ROWS - src
            for step in range((HPARTS * HIDDEN + threads - 1) // threads):
                item = step * threads + lane
                q = wp.min(item // HIDDEN, HPARTS - 1)
                u = item % HIDDEN
                acc = VR()
                if item < HPARTS * HIDDEN:
                    for ii in range(wp.static(HIDDEN // HPARTS)):
                        i = q * (HIDDEN // HPARTS) + ii
                        wi = C(w_hidden[layer * HIDDEN + i, u])
                        for r in range(wp.static(ROWS)):
                            acc[r] = acc[r] + wp.tile_extract(act, src + r, i) * wi
                for r in range(wp.static(ROWS)):
                    wp.tile_scatter_masked(hpart, q * ROWS + r, u, acc[r], item < HPARTS * HIDDEN)
            for step in range((HIDDEN + threads - 1) // threads):
                u = step * threads + lane
                acc = VR()
                if u < HIDDEN:
                    for r in range(wp.static(ROWS)):
                        total = C(0.0)
                        for q in range(wp.static(HPARTS)):
                            total = total + wp.tile_extract(hpart, q * ROWS + r, u)
                        acc[r] = activate(total + b_hidden[layer, u], code)
                for r in range(wp.static(ROWS)):
                    wp.tile_scatter_masked(act, dst + r, u, acc[r], u < HIDDEN)
            src = dst

        opart = wp.tile_zeros(shape=(OPROWS, K), dtype=C, storage="shared")
        for step in range((OPARTS * K + threads - 1) // threads):
            item = step * threads + lane
            q = wp.min(item // K, OPARTS - 1)
            k = item % K
            acc = VR()
            if item < OPARTS * K:
                for ii in range(wp.static(HIDDEN // OPARTS)):
                    i = q * (HIDDEN // OPARTS) + ii
                    wi = C(w_out[i, k])
                    for r in range(wp.static(ROWS)):
                        acc[r] = acc[r] + wp.tile_extract(act, src + r, i) * wi
            for r in range(wp.static(ROWS)):
                wp.tile_scatter_masked(opart, q * ROWS + r, k, acc[r], item < OPARTS * K)
        for step in range((K + threads - 1) // threads):
            k = step * threads + lane
            if k < K:
                for r in range(wp.static(ROWS)):
                    total = C(0.0)
                    for q in range(wp.static(OPARTS)):
                        total = total + wp.tile_extract(opart, q * ROWS + r, k)
                    if base + r < players:
                        weights[base + r, k] = S((total + b_out[0, k]) * scale)

    return SimpleNamespace(dtype=dtype, S=S, C=C, hidden=HIDDEN, rows=ROWS, components=K, module=infer.module,
                           infer=infer, parts=HPARTS, threads=min(MAX_THREADS, HPARTS * HIDDEN))


# ----------------------------------------------------------------------------- 2, 3 deform
def _deform_funcs(S, C, K, PPT, module):
    """The skinning kernel's pieces (kept apart from the kernels' orchestration):
    ``joint_tile`` (the joints' transforms into a shared tile), ``decode_vertex`` (a
    vertex's offsets for PPT players),
    ``place_vertex`` (one player's LBS of it, its offset stored) and ``unit``."""
    h = rotation_helpers(C, module)
    V3 = h.V3
    load_quat, quat_matrix = h.load_quat, h.quat_matrix
    M34 = wp.types.matrix(shape=(3, 4), dtype=C)  # skinning transform [R | t]
    VO = wp.types.vector(length=3 * PPT, dtype=C)  # a vertex's offsets for PPT players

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
    def joint_tile(fk: Any, rows: int, first: int, players: int, rot: wp.array3d(dtype=C),
                   heights: wp.array(dtype=C), lane: int, threads: int):  # fmt: skip
        """Fill the shared tile fk (rows, N_SPINE) with the spine joints' transforms of
        players first .. first + rows - 1 (a lane a (player, joint); cooperative)."""
        for step in range((rows * N_SPINE + threads - 1) // threads):
            item = step * threads + lane
            row = item // N_SPINE
            j = item % N_SPINE
            ok = item < rows * N_SPINE and first + row < players
            T = M34()
            if ok:
                T = joint_transform(rot, heights, first + row, j + 1)
            wp.tile_scatter_masked(fk, row, j, T, ok)

    @wp.func(module=module)
    def decode_vertex(weights: wp.array2d(dtype=S), basis: wp.array2d(dtype=S), first: int, stride: int, last: int,
                      v: int):  # fmt: skip
        """weights @ basis at vertex v for players first + stride q (q < PPT; rows past
        ``last`` read row ``last``): the sum over K in order. The vertex's K x 3 basis
        values are read once for its PPT players."""
        acc = VO()
        for k in range(wp.static(K)):
            b0 = C(basis[k, 3 * v])
            b1 = C(basis[k, 3 * v + 1])
            b2 = C(basis[k, 3 * v + 2])
            for q in range(wp.static(PPT)):
                wk = C(weights[wp.min(first + stride * q, last), k])
                acc[3 * q] = acc[3 * q] + wk * b0
                acc[3 * q + 1] = acc[3 * q + 1] + wk * b1
                acc[3 * q + 2] = acc[3 * q + 2] + wk * b2
        return acc

    @wp.func(module=module)
    def place_vertex(acc: VO, q: int, p: int, v: int, fk: Any, row: int, mean: wp.array(dtype=C),
                     rest: wp.array2d(dtype=C), skin_weights: wp.array2d(dtype=C),
                     offsets: wp.array3d(dtype=S)):  # fmt: skip
        """Player p's vertex v: offset = mean + acc[q] (stored), position = (sum_j w_vj
        [R_j | t_j]) (rest + offset) with the spine joints' transforms in row ``row`` of the
        shared tile fk (:func:`joint_tile`)."""
        w0 = skin_weights[v, 0]  # pelvis: the identity
        T = M34(w0, C(0.0), C(0.0), C(0.0), C(0.0), w0, C(0.0), C(0.0), C(0.0), C(0.0), w0, C(0.0))
        for j in range(N_SPINE):
            T = T + skin_weights[v, j + 1] * wp.tile_extract(fk, row, j)
        x = V3()
        for c in range(3):
            o = mean[3 * v + c] + acc[3 * q + c]
            offsets[p, v, c] = S(o)
            x[c] = rest[v, c] + o
        return V3(((T[0, 0] * x[0] + T[0, 1] * x[1]) + T[0, 2] * x[2]) + T[0, 3],
                  ((T[1, 0] * x[0] + T[1, 1] * x[1]) + T[1, 2] * x[2]) + T[1, 3],
                  ((T[2, 0] * x[0] + T[2, 1] * x[1]) + T[2, 2] * x[2]) + T[2, 3])

    @wp.func(module=module)
    def unit(n: V3):
        length = wp.max(wp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), C(MIN_NORMAL_LENGTH))
        return V3(n[0] / length, n[1] / length, n[2] / length)

    return SimpleNamespace(V3=V3, M34=M34, VO=VO, joint_tile=joint_tile, decode_vertex=decode_vertex,
                           place_vertex=place_vertex, unit=unit)


def _build_deform(dtype, K, PPT, MAXF):
    """``skin`` (blocks of players x vertices) then ``normals`` (a thread per (player,
    vertex), positions read back from global memory)."""
    S, C = DTYPES[dtype]
    module = f"swishbench_warp_fused_deform_{dtype}_k{K}_t{PPT}_f{MAXF}"
    f = _deform_funcs(S, C, K, PPT, module)
    V3, M34 = f.V3, f.M34
    joint_tile, decode_vertex, place_vertex, unit = f.joint_tile, f.decode_vertex, f.place_vertex, f.unit
    PG = PLAYER_LANES * PPT  # players a block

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
        """Decode + forward kinematics + blended LBS of PG players x DEFORM_VERTS vertices.

        Rotations and positions are stored in the compute precision
        (backends.base.WIDE_BUFFERS). ``players_fast``: the grid is (vertex chunks, player
        chunks), so that consecutive blocks share basis columns (L1/L2 hits); else
        (player chunks, vertex chunks)."""
        g0, g1, lane = wp.tid()
        bp = g0
        bv = g1
        if players_fast != 0:
            bp = g1
            bv = g0
        threads = wp.block_dim()
        players = positions.shape[0]
        n_vert = positions.shape[1]
        p0 = bp * PG
        v0 = bv * DEFORM_VERTS

        fk = wp.tile_zeros(shape=(PG, N_SPINE), dtype=M34, storage="shared")
        joint_tile(fk, PG, p0, players, rot, heights, lane, threads)

        # Lanes run along vertices: a warp is one player lane, so its weight reads broadcast.
        for step in range((PLAYER_LANES * DEFORM_VERTS + threads - 1) // threads):
            slot = step * threads + lane
            pl = slot // DEFORM_VERTS
            v = v0 + slot % DEFORM_VERTS
            if slot < PLAYER_LANES * DEFORM_VERTS and v < n_vert:
                acc = decode_vertex(weights, basis, p0 + pl, PLAYER_LANES, players - 1, v)
                for q in range(wp.static(PPT)):
                    row = pl + PLAYER_LANES * q
                    p = p0 + row
                    if p < players:
                        x = place_vertex(acc, q, p, v, fk, row, mean, rest, skin_weights, offsets)
                        for c in range(3):
                            positions[p, v, c] = x[c]

    @wp.kernel(enable_backward=False, module=module)
    def normals(
        positions: wp.array3d(dtype=C),
        weld: wp.array(dtype=wp.int32),
        adj: wp.array3d(dtype=wp.int32),
        out: wp.array3d(dtype=S),
    ):
        """Unit vertex normal of (player, vertex): the sum of the area-weighted normals of
        the faces of its weld id (adj[u] holds their corners, a face once per corner of
        that id, as the reference; padded with (0, 0, 0), which adds exactly zero)."""
        p, v = wp.tid()
        u = weld[v]
        n = V3()
        for e in range(wp.static(MAXF)):
            i0 = adj[u, e, 0]
            i1 = adj[u, e, 1]
            i2 = adj[u, e, 2]
            a = V3(positions[p, i0, 0], positions[p, i0, 1], positions[p, i0, 2])
            e1 = V3(positions[p, i1, 0], positions[p, i1, 1], positions[p, i1, 2]) - a
            e2 = V3(positions[p, i2, 0], positions[p, i2, 1], positions[p, i2, 2]) - a
            n = n + wp.cross(e1, e2)
        nn = unit(n)
        for c in range(3):
            out[p, v, c] = S(nn[c])

    return SimpleNamespace(dtype=dtype, S=S, C=C, ppt=PPT, players=PG, max_faces=MAXF,
                           module=skin.module, skin=skin, normals=normals, launches=2)


# ----------------------------------------------------------------------------- 4 select
def _build_select(dtype, K):
    S, C = DTYPES[dtype]
    module = f"swishbench_warp_fused_select_{dtype}_k{K}"

    @wp.kernel(enable_backward=False, module=module)
    def select(weights: wp.array2d(dtype=S), keys_t: wp.array2d(dtype=C), index: wp.array(dtype=wp.int32)):
        """Nearest key of player p: a lane per key (keys stored (K, keys): a warp's lanes
        read consecutive addresses), the squared distance summed over K in order.

        Ties go to the lowest key index: each lane keeps its first best key (strict <),
        then the block takes the minimum distance and the lowest index at it. No finite
        distance (non-finite weights) selects nothing: index -1, a visible mark."""
        p, lane = wp.tid()
        threads = wp.block_dim()
        n_keys = keys_t.shape[1]
        best_d = C(wp.inf)
        best_m = n_keys
        for m in range(lane, n_keys, threads):
            d = C(0.0)
            for k in range(wp.static(K)):
                diff = C(weights[p, k]) - keys_t[k, m]
                d += diff * diff
            if d < best_d:
                best_d = d
                best_m = m
        d_min = wp.tile_extract(wp.tile_min(wp.tile(best_d)), 0)
        candidate = n_keys
        if best_d == d_min:
            candidate = best_m
        k = wp.tile_extract(wp.tile_min(wp.tile(candidate)), 0)
        if k >= n_keys:
            k = -1
        if lane == 0:
            index[p] = wp.int32(k)

    return SimpleNamespace(dtype=dtype, S=S, C=C, module=select.module, select=select)


# ----------------------------------------------------------------------------- 5 unpack
def _build_unpack(dtype, T, TPT):
    S, C = DTYPES[dtype]
    module = f"swishbench_warp_fused_unpack_{dtype}_{T.__name__}_t{TPT}"
    decode_texel, blend_texel = texel_decoder(C, module)
    VT = wp.types.vector(length=2 * TPT, dtype=C)  # TPT texels x 2 channels

    @wp.kernel(enable_backward=False, module=module)
    def unpack(
        index: wp.array(dtype=wp.int32),
        codebook: wp.array4d(dtype=wp.uint8),
        codes: wp.array(dtype=wp.uint8),
        code_bytes: int,
        n_maps: int,
        n_by: int,
        n_bx: int,
        textures: wp.array4d(dtype=T),
        decay: C,
    ):
        """TPT consecutive texels of a row of player p's map (the map's width a multiple of
        TPT), VQ-decoded and blended in place: all of them read, then all written, so the
        reads are not held behind the writes (the arrays may alias, as far as the compiler
        knows), with the per-stage plan's arithmetic (warp_runtime.texel_decoder). A
        thread of TPT texels also divides the grid a launch walks through by TPT."""
        p, group = wp.tid()
        width = textures.shape[2]
        y = (group * TPT) // width
        x0 = (group * TPT) % width
        k = int(index[p])
        if k < 0 or k >= n_maps:  # no valid selection: a visible mark
            for t in range(wp.static(TPT)):
                for c in range(2):
                    textures[p, y, x0 + t, c] = T(wp.nan)
        else:
            out = VT()
            for t in range(wp.static(TPT)):
                for c in range(2):
                    out[2 * t + c] = decode_texel(codebook, codes, code_bytes, k, n_by, n_bx, y, x0 + t, c)
            if decay != C(0.0):
                for t in range(wp.static(TPT)):
                    for c in range(2):
                        out[2 * t + c] = blend_texel(out[2 * t + c], C(textures[p, y, x0 + t, c]), decay)
            for t in range(wp.static(TPT)):
                for c in range(2):
                    textures[p, y, x0 + t, c] = T(out[2 * t + c])

    return SimpleNamespace(dtype=dtype, S=S, C=C, texels=TPT, module=unpack.module, unpack=unpack)


# ----------------------------------------------------------------------------- host side
class FusedPlan:
    """The runtime frame as 5 recorded launches (deform is two) over a runtime's buffers.

    ``buffers`` are the runtime's per-player arrays (the contract's names, those
    ``layout.buffers()`` lists, storage dtype; ``index`` int32): ``rotations`` (P, 4, 4),
    ``weights`` (P, K), ``offsets``/``positions``/``normals`` (Pm, N, 3) [m], ``index``
    (Pn,), ``textures`` (Pn, H, W, 2). The plan uploads the model's constants in its own
    layouts (padded MLP, transposed keys, padded adjacency); :attr:`allocations` lists
    them (ALLOCATION_NAMES keys -> bytes), :attr:`per_player` says which of them are
    per-player (key -> players; none today).

    :attr:`stages` maps each stage of the layout to its launch callables (each stage runs
    alone: select writes ``index``, unpack reads it); :attr:`frame` is the frame as
    (stage, launches) steps. Only the kernels of the layout's stages are built and
    compiled. ``drama`` must be validated by the caller.

    Tuning (defaults are the design's): ``block_dim`` threads a block (THREADS on CUDA, 1
    on CPU), ``mlp_rows`` players a block of the inference kernel (:func:`mlp_rows`),
    ``mlp_parts`` parts of its hidden sums (:func:`mlp_parts`),
    ``deform_ppt`` players a deform block (a thread, split) (:func:`deform_ppt`),
    ``players_fast`` the split skinning grid order, ``unpack_texels`` texels a thread.

    A layout with dynamic players takes the ``dynamics`` stage's launches from the caller
    (the runtime's per-stage launches: the stage's state and network are the runtime's);
    they run after inference and before everything that reads the weights.
    """

    def __init__(self, wp, device, dtype, model, layout, buffers, drama=1.0, decay=0.0, block_dim=None,
                 mlp_rows=None, deform_ppt=None, players_fast=True, unpack_texels=UNPACK_TEXELS, mlp_parts=None,
                 dynamics=None):
        if layout.runs("dynamics") and dynamics is None:
            raise ValueError("warp fused plan: a layout with dynamic players needs the dynamics stage's launches")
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
        self._texels = int(unpack_texels)
        self._mlp_parts = mlp_parts
        self._hidden = _round_up(max(W.shape[0] for W in model.net_weights[:-1]), MLP_ALIGN)  # padded hidden width
        self.buffers = buffers
        self.allocations, self.per_player = {}, {}
        self._const = self._upload()
        self.k = self._kernels(mlp_rows, deform_ppt)
        # The inference kernel runs a lane per part of a sum on CUDA (unless block_dim is given).
        self.block_dims = {stage: self.block_dim for stage in self.k}
        if self.dev.is_cuda and not block_dim:
            if "inference" in self.k:
                self.block_dims["inference"] = self.k["inference"].threads
            if "unpack" in self.k:
                self.block_dims["unpack"] = PLAIN_THREADS
        self._normals_block = PLAIN_THREADS if self.dev.is_cuda and not block_dim else self.block_dim
        t0 = time.perf_counter()
        for stage, kernels in self.k.items():
            wp.load_module(kernels.module, device=self.dev, block_dim=self.block_dims[stage])
        # Recording loads any other block_dim variant a launch needs (normals in the deform module).
        self.stages = {stage: list(dynamics) if stage == "dynamics" else self._record(stage) for stage in layout.stages}
        self.compile_seconds = time.perf_counter() - t0
        self.frame = [(stage, self.stages[stage]) for stage in layout.stages]

    # -- kernels, constants ------------------------------------------------------------
    def _kernels(self, rows, ppt):
        """The kernel sets of the layout's stages, by compile-time size."""
        lay, m, dt = self.layout, self.model, self.dtype
        k = {}
        if lay.runs("inference"):
            rows = rows or mlp_rows(lay.count("inference"))
            k["inference"] = infer_kernels(dt, self._hidden, m.components, rows,
                                           self._mlp_parts or mlp_parts(lay.count("inference"), rows))
        if lay.runs("deform"):
            ppt = ppt or deform_ppt(lay.count("deform"))
            k["deform"] = deform_kernels(dt, m.components, ppt, self._const["adj"].shape[1])
        if lay.runs("select"):
            k["select"] = select_kernels(dt, m.components)
        if lay.runs("unpack"):
            texels = self._texels if m.map_shape[1] % self._texels == 0 else 1
            k["unpack"] = unpack_kernels(dt, self.buffers["textures"].dtype, texels)
        return k

    def _array(self, key, a, dtype):
        arr = self._wp.array(np.ascontiguousarray(a), dtype=dtype, device=self.dev)
        self.allocations[key] = self.allocations.get(key, 0) + arr.capacity
        return arr

    def _upload(self):
        m, lay = self.model, self.layout
        S, C = DTYPES[self.dtype]
        c = {}
        if lay.runs("inference"):
            w_in, b_in, w_hid, b_hid, n_hidden, w_out, b_out = padded_mlp(m, self._hidden)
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
            c.update(rest=self._array("mesh", m.rest, C), skin_weights=self._array("mesh", m.skin_weights, C),
                     heights=self._array("mesh", m.joint_heights, C),
                     weld=self._array("mesh", np.asarray(m.weld, dtype=np.int32), wp.int32),
                     adj=self._array("mesh", padded_adjacency(m.faces, m.weld), wp.int32))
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
    def _tiled(self, kernel, grid, inputs, block_dim=None):
        return self._wp.launch_tiled(kernel, dim=grid, inputs=inputs, device=self.dev,
                                     block_dim=block_dim or self.block_dim, record_cmd=True).launch

    def _plain(self, kernel, dim, inputs, block_dim=None):
        return self._wp.launch(kernel, dim=dim, inputs=inputs, device=self.dev, block_dim=block_dim or self.block_dim,
                               record_cmd=True).launch

    def _record(self, stage):
        c, m, lay, b = self._const, self.model, self.layout, self.buffers
        k = self.k[stage]
        span, p = lay.span(stage), lay.count(stage)
        C = k.C
        if stage == "inference":
            return [self._tiled(k.infer, (-(-p // k.rows),), [
                b["rotations"], C(self.drama), int(self.drama != 1.0), c["f_min"], c["f_max"], c["f_mean"],
                c["f_std"], c["w_in"], c["b_in"], c["w_hidden"], c["b_hidden"], c["n_hidden"], c["w_out"],
                c["b_out"], ACTIVATIONS[m.activation], C(m.weight_scale), b["weights"], p],
                self.block_dims["inference"])]
        if stage == "deform":
            n = len(m.rest)
            grid = (-(-p // k.players), -(-n // DEFORM_VERTS))
            return [
                self._tiled(k.skin, grid[::-1] if self.players_fast else grid, [
                    b["weights"][span], b["rotations"][span], c["basis"], c["mean"], c["heights"], c["rest"],
                    c["skin_weights"], b["offsets"], b["positions"], int(self.players_fast)]),
                self._plain(k.normals, (p, n), [b["positions"], c["weld"], c["adj"], b["normals"]],
                            self._normals_block),
            ]
        if stage == "select":
            return [self._tiled(k.select, (p,), [b["weights"][span], c["keys_t"], b["index"]])]
        if stage == "unpack":
            h, w = m.map_shape
            code_bytes, n_maps, n_by, n_bx = c["code_shape"]
            return [self._plain(k.unpack, (p, h * w // k.texels), [
                b["index"], c["codebook"], c["codes"], code_bytes, n_maps, n_by, n_bx, b["textures"],
                C(self.decay)], self.block_dims["unpack"])]
        raise ValueError(f"warp fused plan: unknown stage '{stage}'")

    # -- running -------------------------------------------------------------------------
    def run(self, stage):
        """Launch one stage (as recorded in :attr:`stages`)."""
        for launch in self.stages[stage]:
            launch()

    def run_frame(self):
        """Launch the whole frame (:attr:`frame`)."""
        for _, launches in self.frame:
            for launch in launches:
                launch()

    def run_frame_forked(self, side):
        """The frame as its dependency graph, on CUDA: inference (and dynamics), then deform
        on the current stream beside select + unpack on stream ``side``, joined before
        returning. Captured in a CUDA graph, the two branches overlap; the frame's critical
        path is then inference -> (dynamics ->) deform."""
        wp, steps = self._wp, dict(self.frame)
        main = wp.get_stream(self.dev)
        for stage in ("inference", "dynamics"):  # select reads the weights dynamics changes
            for launch in steps.get(stage, []):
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
