###########################################################################
# Swish runtime stages in NVIDIA Warp
#
# The four runtime stages of :mod:`swishbench.kernels.numpy_runtime` (the float64
# oracle: same definitions, same order of operations where it matters) as flat
# Warp kernels on flat arrays, one thread per output element:
#
#   inference  features (one thread per player: drama, rotation vectors, clamp,
#              normalise), then one launch per dense layer: a tiled GEMM
#              (wp.tile_matmul over a block of TILE_M players, the default on CPU
#              and CUDA) or one thread per (player, unit);
#   deform     PCA decode (tiled GEMM, or one thread per output float), forward
#              kinematics of the 5-joint chain (one thread per player), blended
#              linear skinning (one thread per vertex), face normals accumulated
#              by weld id with wp.atomic_add, then a per-vertex gather + normalise;
#   select     squared distances to the database keys (one thread per (player, key)),
#              then the nearest (one thread per player; ties -> lowest index);
#   unpack     VQ decode + temporal blend in place (one thread per texel).
#
# Kernels are built per runtime dtype by :func:`runtime_kernels` (closures over the
# storage dtype S of the runtime's buffers and the compute dtype C of the arithmetic:
# float16 buffers compute in float32; rotations and positions are stored in C, see
# backends.base.WIDE_BUFFERS), one Warp module per dtype, so a process only compiles the
# dtypes it uses. Importing this module imports warp; only
# :mod:`swishbench.backends.warp_backend` imports it.
###########################################################################

import math
from types import SimpleNamespace

import warp as wp

from swishbench import rig

# Storage dtype -> (storage, compute) Warp scalar types.
DTYPES = {
    "float64": (wp.float64, wp.float64),
    "float32": (wp.float32, wp.float32),
    "float16": (wp.float16, wp.float32),
}

# SwishModel.activation -> the code the dense kernels branch on (0: linear output layer).
ACTIVATIONS = {"linear": 0, "relu": 1, "elu": 2, "tanh": 3, "gelu": 4, "silu": 5}

N_SPINE = rig.N_SPINE  # spine joints with a rotation (the pelvis root is fixed)
N_JOINTS = len(rig.JOINT_NAMES)  # pelvis + spine_0..3: skinning transforms
SMALL_ANGLE = 1e-12  # quat log/exp switch to their limits below this (as the reference)
MIN_NORMAL_LENGTH = 1e-30  # vertex normals: n / max(|n|, this)
SQRT2 = math.sqrt(2.0)

# Tiled GEMM: one block of TILE_THREADS threads per TILE_M players x TILE_N outputs, TILE_K
# inputs a step (on CPU a block is one thread).
TILE_M = 16
TILE_N = 32
TILE_K = 32
TILE_THREADS = 64

_KERNELS = {}
_TILE_KERNELS = {}


def module_name(dtype):
    return f"swishbench_warp_runtime_{dtype}"


def runtime_kernels(dtype):
    """The runtime kernels of one storage dtype (built once per process)."""
    if dtype not in _KERNELS:
        _KERNELS[dtype] = _build_runtime_kernels(dtype)
    return _KERNELS[dtype]


def texel_decoder(C, module):
    """The VQ decode and temporal blend of one texel value in compute dtype ``C``, shared by
    the unpack kernels of both plans (:func:`texel_unpacker` and the fused plan's):
    ``decode_texel(codebook, codes, code_bytes, k, n_by, n_bx, y, x, c)`` is channel c of
    texel (y, x) of map k; ``blend_texel(decoded, previous, decay)`` the temporal filter.
    ``codes`` are the block indices (maps, H/b, W/b) as raw little-endian bytes,
    ``code_bytes`` (1 or 2) each, so uint8 and uint16 databases share one function."""

    @wp.func(module=module)
    def decode_texel(
        codebook: wp.array4d(dtype=wp.uint8), codes: wp.array(dtype=wp.uint8), code_bytes: int, k: int,
        n_by: int, n_bx: int, y: int, x: int, c: int,
    ):  # fmt: skip
        block = codebook.shape[1]
        o = (k * n_by + y // block) * n_bx + x // block
        code = int(codes[o])
        if code_bytes == 2:
            code = int(codes[2 * o]) + int(codes[2 * o + 1]) * 256
        return C(codebook[code, y % block, x % block, c]) / C(127.5) - C(1.0)

    @wp.func(module=module)
    def blend_texel(decoded: C, previous: C, decay: C):
        return (C(1.0) - decay) * decoded + decay * previous

    return decode_texel, blend_texel


def texel_unpacker(C, T, module):
    """The per-texel body of the per-stage ``unpack`` kernel: texel (y, x) of player p from
    map k, VQ-decoded and blended into ``textures`` (stored in T) at ``decay``, computed in
    C; NaN where k is no valid selection (a visible mark). See :func:`texel_decoder`."""
    decode_texel, blend_texel = texel_decoder(C, module)

    @wp.func(module=module)
    def unpack_texel(
        textures: wp.array4d(dtype=T), p: int, y: int, x: int, k: int,
        codebook: wp.array4d(dtype=wp.uint8), codes: wp.array(dtype=wp.uint8), code_bytes: int,
        n_maps: int, n_by: int, n_bx: int, decay: C,
    ):  # fmt: skip
        if k < 0 or k >= n_maps:
            for c in range(2):
                textures[p, y, x, c] = T(wp.nan)
        else:
            for c in range(2):
                out = decode_texel(codebook, codes, code_bytes, k, n_by, n_bx, y, x, c)
                if decay != C(0.0):
                    out = blend_texel(out, C(textures[p, y, x, c]), decay)
                textures[p, y, x, c] = T(out)

    return unpack_texel


def rotation_helpers(C, module):
    """The quaternion and activation functions every warp runtime kernel set uses, in
    compute dtype ``C``, registered in warp module ``module`` (the per-stage kernels here
    and the fused plan, kernels/warp_fused.py): ``V3``, ``Q`` (w, x, y, z), ``M33`` and
    ``load_quat``, ``quat_log``, ``quat_matrix``, ``activate``."""
    V3 = wp.types.vector(length=3, dtype=C)
    Q = wp.types.vector(length=4, dtype=C)  # (w, x, y, z)
    M33 = wp.types.matrix(shape=(3, 3), dtype=C)

    @wp.func(module=module)
    def load_quat(rot: wp.array3d(dtype=C), p: int, j: int):
        """Joint j's rotation of player p, normalised in compute precision."""
        q = Q(C(rot[p, j, 0]), C(rot[p, j, 1]), C(rot[p, j, 2]), C(rot[p, j, 3]))
        n = wp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        return Q(q[0] / n, q[1] / n, q[2] / n, q[3] / n)

    @wp.func(module=module)
    def quat_log(q: Q):
        """Rotation vector of a unit quaternion, sign chosen with w >= 0."""
        w = q[0]
        x = q[1]
        y = q[2]
        z = q[3]
        if w < C(0.0):
            w = -w
            x = -x
            y = -y
            z = -z
        s = wp.sqrt(x * x + y * y + z * z)
        angle = C(2.0) * wp.atan2(s, w)
        scale = C(2.0)  # limit 2/w at s -> 0
        if s > C(SMALL_ANGLE):
            scale = angle / s
        return V3(x * scale, y * scale, z * scale)

    @wp.func(module=module)
    def quat_matrix(q: Q):
        w = q[0]
        x = q[1]
        y = q[2]
        z = q[3]
        one = C(1.0)
        two = C(2.0)
        return M33(
            one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
            two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
            two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y),
        )  # fmt: skip

    @wp.func(module=module)
    def activate(x: C, code: int):
        """ACTIVATIONS[name] -> name(x); 0 (linear) and unknown codes return x."""
        if code == 1:  # relu
            return wp.max(x, C(0.0))
        if code == 2:  # elu
            if x > C(0.0):
                return x
            return wp.exp(x) - C(1.0)
        if code == 3:
            return wp.tanh(x)
        if code == 4:  # exact (erf) form, as torch.nn.GELU()
            return C(0.5) * x * (C(1.0) + wp.erf(x / C(SQRT2)))
        if code == 5:  # silu
            return x / (C(1.0) + wp.exp(-x))
        return x

    return SimpleNamespace(V3=V3, Q=Q, M33=M33, load_quat=load_quat, quat_log=quat_log, quat_matrix=quat_matrix,
                           activate=activate)


def _build_runtime_kernels(dtype):
    """The per-stage kernel sets of storage dtype ``dtype`` (compute dtype C), in one warp
    module, as one namespace: each stage's kernels come from its own builder below."""
    S, C = DTYPES[dtype]
    module = module_name(dtype)
    h = rotation_helpers(C, module)
    h.dense_value = _dense_value(S, C, module)
    kernels = {}
    for build in (_inference_kernels, _deform_kernels, _select_kernels, _unpack_kernels, _dynamics_kernels):
        kernels.update(build(S, C, module, h))
    return SimpleNamespace(dtype=dtype, S=S, C=C, V3=h.V3, M33=h.M33, module=kernels["features"].module,
                           activate=h.activate, **kernels)


def _dynamics_kernels(S, C, module, h):
    """The dynamics stage (kernels/numpy_dynamics.py): ``dynamics_input`` (one thread a
    player: features, the restart test, the network's input x), the hidden layers as
    inference's ``dense_hidden``, then ``dynamics_output`` (one thread per (player,
    component): the last layer plus the linear part, clamped, added to the weights, the
    state advanced). The state and features are in C (float32 for float16 storage)."""
    load_quat, quat_log, linear_value = h.load_quat, h.quat_log, h.dense_value

    @wp.kernel(enable_backward=False, module=module)
    def dynamics_input(
        rot: wp.array3d(dtype=C), state: wp.array2d(dtype=C), k: int, fps: C, rscale: C,
        v_std: wp.array(dtype=C), f_mean: wp.array(dtype=C), f_std: wp.array(dtype=C), f_min: wp.array(dtype=C),
        f_max: wp.array(dtype=C), v_lim: wp.array(dtype=C), teleport: C, x: wp.array2d(dtype=C), feat: wp.array2d(dtype=C), cold: wp.array(dtype=wp.int32),
    ):  # fmt: skip
        p = wp.tid()
        nf = 3 * N_SPINE
        restart = int(state[p, 2 * k + 2 * nf] == C(0.0))
        for j in range(N_SPINE):
            rv = quat_log(load_quat(rot, p, j))
            for c in range(3):
                feat[p, 3 * j + c] = rv[c]
                if not (wp.abs(rv[c] - state[p, 2 * k + 3 * j + c]) <= teleport):  # a jump (or a NaN)
                    restart = 1
        for c in range(2 * k + 2 * nf + 1):  # a state that is not all finite restarts: a NaN never persists
            if not wp.isfinite(state[p, c]):
                restart = 1
        cold[p] = restart
        for c in range(k):
            r1 = C(0.0)
            r2 = C(0.0)
            if restart == 0:
                r1 = state[p, c]
                r2 = state[p, k + c]
            x[p, c] = r1 / rscale
            x[p, k + c] = r2 / rscale
        for c in range(nf):
            f = C(feat[p, c])
            f1 = f
            f2 = f
            if restart == 0:
                f1 = state[p, 2 * k + c]
                f2 = state[p, 2 * k + nf + c]
            v0 = wp.min(wp.max((f - f1) * fps, -v_lim[c]), v_lim[c])
            v1 = wp.min(wp.max((f1 - f2) * fps, -v_lim[c]), v_lim[c])
            x[p, 2 * k + c] = v0 / v_std[c]
            x[p, 2 * k + nf + c] = v1 / v_std[c]
            x[p, 2 * k + 2 * nf + c] = (wp.min(wp.max(f, f_min[c]), f_max[c]) - f_mean[c]) / f_std[c]

    @wp.kernel(enable_backward=False, module=module)
    def dynamics_output(
        hidden: wp.array2d(dtype=C), wt: wp.array2d(dtype=S), b: wp.array(dtype=S), x: wp.array2d(dtype=C),
        skip_t: wp.array2d(dtype=S), skip_b: wp.array(dtype=S), rscale: C, r_lim: wp.array(dtype=C),
        feat: wp.array2d(dtype=C), cold: wp.array(dtype=wp.int32), weights: wp.array2d(dtype=S),
        state: wp.array2d(dtype=C),
    ):  # fmt: skip
        p, o = wp.tid()
        k = weights.shape[1]
        nf = 3 * N_SPINE
        y = linear_value(hidden, wt, b, p, o) + linear_value(x, skip_t, skip_b, p, o)
        r = wp.min(wp.max(rscale * y, -r_lim[o]), r_lim[o])
        weights[p, o] = S(C(weights[p, o]) + r)
        r1 = C(0.0)
        if cold[p] == 0:
            r1 = state[p, o]
        state[p, k + o] = r1
        state[p, o] = r
        c = o
        while c < nf:  # the features: component o, o + K, ... of them
            f1 = feat[p, c]
            if cold[p] == 0:
                f1 = state[p, 2 * k + c]
            state[p, 2 * k + nf + c] = f1
            state[p, 2 * k + c] = feat[p, c]
            c += k
        if o == 0:
            state[p, 2 * k + 2 * nf] = C(1.0)

    return {"dynamics_input": dynamics_input, "dynamics_output": dynamics_output}


def _dense_value(S, C, module):
    """``dense_value(x, wt, b, p, o)``: output o of player p of a dense layer, x (P, in) in C,
    wt (in, out) and b in S, accumulated in C (inference's layers and the dynamics stage's)."""

    @wp.func(module=module)
    def dense_value(x: wp.array2d(dtype=C), wt: wp.array2d(dtype=S), b: wp.array(dtype=S), p: int, o: int):
        acc = C(0.0)
        for i in range(wt.shape[0]):
            acc += x[p, i] * C(wt[i, o])
        return acc + C(b[o])

    return dense_value


def _inference_kernels(S, C, module, h):
    """features (rotations -> normalised rotation vectors) and the dense layers, one
    thread per (player, unit)."""
    load_quat, quat_log, activate, dense_value = h.load_quat, h.quat_log, h.activate, h.dense_value

    @wp.kernel(enable_backward=False, module=module)
    def features(
        rot: wp.array3d(dtype=C),
        drama: C,
        use_drama: int,
        f_min: wp.array(dtype=C),
        f_max: wp.array(dtype=C),
        f_mean: wp.array(dtype=C),
        f_std: wp.array(dtype=C),
        z: wp.array2d(dtype=C),
    ):
        """z (P, 12): clamped, normalised rotation vectors of the (dramatised) pose."""
        p = wp.tid()
        for j in range(N_SPINE):
            f = quat_log(load_quat(rot, p, j))
            if use_drama != 0:  # scales the rotation vector, never re-wrapped (numpy_runtime.features)
                f = f * drama
            for c in range(3):
                k = 3 * j + c
                v = wp.min(wp.max(f[c], f_min[k]), f_max[k])
                z[p, k] = (v - f_mean[k]) / f_std[k]

    @wp.kernel(enable_backward=False, module=module)
    def dense_hidden(
        x: wp.array2d(dtype=C), wt: wp.array2d(dtype=S), b: wp.array(dtype=S), y: wp.array2d(dtype=C), code: int
    ):
        """y = act(x @ wt + b), one thread per (player, unit)."""
        p, o = wp.tid()
        y[p, o] = activate(dense_value(x, wt, b, p, o), code)

    @wp.kernel(enable_backward=False, module=module)
    def dense_output(
        x: wp.array2d(dtype=C), wt: wp.array2d(dtype=S), b: wp.array(dtype=S), y: wp.array2d(dtype=S), scale: C
    ):
        """Linear output layer times weight_scale: the PCA weights."""
        p, o = wp.tid()
        y[p, o] = S(dense_value(x, wt, b, p, o) * scale)

    return {"features": features, "dense_hidden": dense_hidden, "dense_output": dense_output}


def _deform_kernels(S, C, module, h):
    """PCA decode, forward kinematics, skinning and normals."""
    V3, M33 = h.V3, h.M33
    load_quat, quat_matrix = h.load_quat, h.quat_matrix

    @wp.kernel(enable_backward=False, module=module)
    def decode(
        w: wp.array2d(dtype=S), basis: wp.array2d(dtype=S), mean: wp.array(dtype=S), offsets: wp.array2d(dtype=S)
    ):
        """offsets (P, 3N) = mean + w @ basis, one thread per output float."""
        p, j = wp.tid()
        acc = C(0.0)
        for k in range(basis.shape[0]):
            acc += C(w[p, k]) * C(basis[k, j])
        offsets[p, j] = S(C(mean[j]) + acc)

    @wp.kernel(enable_backward=False, module=module)
    def forward_kinematics(
        rot: wp.array3d(dtype=C), heights: wp.array(dtype=C), R: wp.array2d(dtype=M33), t: wp.array2d(dtype=V3)
    ):
        """Skinning transforms (rest -> posed) of pelvis and spine joints, one thread per player."""
        p = wp.tid()
        zero = C(0.0)
        rot_w = wp.identity(n=3, dtype=C)
        pos = V3(zero, heights[0], zero)
        R[p, 0] = rot_w
        t[p, 0] = V3(zero, zero, zero)
        for j in range(1, N_JOINTS):
            # The joint follows its parent's rotation; its own rotation applies below it.
            pos = pos + rot_w @ V3(zero, heights[j] - heights[j - 1], zero)
            rot_w = rot_w @ quat_matrix(load_quat(rot, p, j - 1))
            R[p, j] = rot_w
            t[p, j] = pos - rot_w @ V3(zero, heights[j], zero)

    @wp.kernel(enable_backward=False, module=module)
    def skin(
        offsets: wp.array3d(dtype=S),
        rest: wp.array2d(dtype=C),
        skin_weights: wp.array2d(dtype=C),
        R: wp.array2d(dtype=M33),
        t: wp.array2d(dtype=V3),
        positions: wp.array3d(dtype=C),
    ):
        """Blended linear skinning of rest + offset, one thread per (player, vertex).
        Positions are stored in the compute precision (float32 for float16 runtimes:
        world-space values near 1.3 m need it, see backends.base.WIDE_BUFFERS)."""
        p, v = wp.tid()
        A = M33()
        b = V3()
        for j in range(N_JOINTS):
            wj = skin_weights[v, j]
            A = A + wj * R[p, j]
            b = b + wj * t[p, j]
        x = V3(rest[v, 0] + C(offsets[p, v, 0]), rest[v, 1] + C(offsets[p, v, 1]), rest[v, 2] + C(offsets[p, v, 2]))
        y = A @ x + b
        for c in range(3):
            positions[p, v, c] = y[c]

    @wp.kernel(enable_backward=False, module=module)
    def face_normals(
        positions: wp.array3d(dtype=C),
        faces: wp.array2d(dtype=wp.int32),
        weld: wp.array(dtype=wp.int32),
        accum: wp.array2d(dtype=V3),
    ):
        """Area-weighted face normals summed per weld id (accum zeroed before)."""
        p, f = wp.tid()
        i0 = faces[f, 0]
        i1 = faces[f, 1]
        i2 = faces[f, 2]
        p0 = V3(positions[p, i0, 0], positions[p, i0, 1], positions[p, i0, 2])
        p1 = V3(positions[p, i1, 0], positions[p, i1, 1], positions[p, i1, 2])
        p2 = V3(positions[p, i2, 0], positions[p, i2, 1], positions[p, i2, 2])
        n = wp.cross(p1 - p0, p2 - p0)
        wp.atomic_add(accum, p, weld[i0], n)
        wp.atomic_add(accum, p, weld[i1], n)
        wp.atomic_add(accum, p, weld[i2], n)

    @wp.kernel(enable_backward=False, module=module)
    def vertex_normals(accum: wp.array2d(dtype=V3), weld: wp.array(dtype=wp.int32), normals: wp.array3d(dtype=S)):
        p, v = wp.tid()
        n = accum[p, weld[v]]
        length = wp.max(wp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), C(MIN_NORMAL_LENGTH))
        for c in range(3):
            normals[p, v, c] = S(n[c] / length)

    return {"decode": decode, "forward_kinematics": forward_kinematics, "skin": skin, "face_normals": face_normals,
            "vertex_normals": vertex_normals}


def _select_kernels(S, C, module, h):
    """Key distances and the nearest key."""

    @wp.func(module=module)
    def key_distance(w: wp.array2d(dtype=S), keys: wp.array2d(dtype=S), p: int, m: int):
        d = C(0.0)
        for k in range(keys.shape[1]):
            diff = C(w[p, k]) - C(keys[m, k])
            d += diff * diff
        return d

    @wp.kernel(enable_backward=False, module=module)
    def key_distances(w: wp.array2d(dtype=S), keys: wp.array2d(dtype=S), dist: wp.array2d(dtype=C)):
        """Squared distance of player p's weights to key m, one thread per (player, key)."""
        p, m = wp.tid()
        dist[p, m] = key_distance(w, keys, p, m)

    @wp.kernel(enable_backward=False, module=module)
    def nearest_key(dist: wp.array2d(dtype=C), index: wp.array(dtype=wp.int32)):
        """Argmin over keys, one thread per player; strict < keeps the lowest index on ties."""
        p = wp.tid()
        best = int(0)
        best_d = dist[p, 0]
        for m in range(1, dist.shape[1]):
            d = dist[p, m]
            if d < best_d:
                best_d = d
                best = m
        index[p] = wp.int32(best)

    return {"key_distances": key_distances, "nearest_key": nearest_key}


def _unpack_kernels(S, C, module, h):
    """The VQ decode + temporal blend, for textures stored in S (or C: unpack_for)."""

    def unpack_kernel(T):
        """The unpack kernel for textures stored in T (S, or C where the temporal filter
        needs float32 texels: backends.base.filter_resolves)."""
        unpack_texel = texel_unpacker(C, T, module)

        @wp.kernel(enable_backward=False, module=module if T is S else "unique")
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
            span: int,
        ):
            """VQ-decode texels (y, x0 .. x0 + span) of the selected map and blend them into
            textures in place (span 1 on CUDA; a whole row on CPU, where a thread costs more)."""
            p, y, xs = wp.tid()
            k = int(index[p])
            x_end = wp.min(xs * span + span, textures.shape[2])
            for x in range(xs * span, x_end):
                unpack_texel(textures, p, y, x, k, codebook, codes, code_bytes, n_maps, n_by, n_bx, decay)

        return unpack

    unpack = unpack_kernel(S)
    _wide = {}

    def unpack_for(texture_dtype):
        """unpack for textures of warp dtype ``texture_dtype`` (S, or C)."""
        if texture_dtype is S:
            return unpack
        if "k" not in _wide:
            _wide["k"] = unpack_kernel(C)
        return _wide["k"]

    return {"unpack": unpack, "unpack_for": unpack_for}


# ----------------------------------------------------------------------------- tiles
def tile_dense_kernel(dtype, x_storage, y_storage):
    """A tiled dense layer ``y = act(x @ wt + bias) * scale`` (x (M, in), wt (in, out),
    bias (1, out); ``code`` an ACTIVATIONS value), one block of TILE_THREADS threads per
    TILE_M x TILE_N output tile.

    Operands load as tiles of their own dtype (partial edge tiles read zeros, their
    stores are clipped) and are multiplied in compute precision with wp.tile_matmul.
    ``x_storage``/``y_storage`` pick the storage dtype (else the compute dtype) of x and
    y. Each kernel is its own Warp module (compiled with block_dim TILE_THREADS).
    """
    key = (dtype, bool(x_storage), bool(y_storage))
    if key not in _TILE_KERNELS:
        S, C = DTYPES[dtype]
        X = S if x_storage else C
        Y = S if y_storage else C
        # The activation is a runtime argument of one shared @wp.func: Warp folds "unique"
        # modules whose kernels differ only in a captured function, so none is captured
        # per activation.
        activate = runtime_kernels(dtype).activate

        @wp.kernel(enable_backward=False, module="unique")
        def dense_tiled(
            x: wp.array2d(dtype=X),
            wt: wp.array2d(dtype=S),
            bias: wp.array2d(dtype=S),
            y: wp.array2d(dtype=Y),
            code: int,
            scale: C,
        ):
            i, j = wp.tid()
            acc = wp.tile_zeros(shape=(TILE_M, TILE_N), dtype=C)
            steps = (wt.shape[0] + TILE_K - 1) // TILE_K
            for k in range(steps):
                a = wp.tile_load(x, shape=(TILE_M, TILE_K), offset=(i * TILE_M, k * TILE_K))
                b = wp.tile_load(wt, shape=(TILE_K, TILE_N), offset=(k * TILE_K, j * TILE_N))
                wp.tile_matmul(wp.tile_astype(a, dtype=C), wp.tile_astype(b, dtype=C), acc)
            bt = wp.tile_astype(wp.tile_load(bias, shape=(1, TILE_N), offset=(0, j * TILE_N)), dtype=C)
            out = wp.tile_map(activate, acc + wp.tile_broadcast(bt, shape=(TILE_M, TILE_N)), code) * scale
            wp.tile_store(y, wp.tile_astype(out, dtype=Y), offset=(i * TILE_M, j * TILE_N))

        _TILE_KERNELS[key] = dense_tiled
    return _TILE_KERNELS[key]


def tile_grid(rows, cols):
    """launch_tiled dim covering a (rows, cols) output."""
    return (-(-rows // TILE_M), -(-cols // TILE_N))
