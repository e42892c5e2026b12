"""Swish's runtime stages, numba (CPU, ``parallel=True``, cached): float64 and float32.

The same four stages as :mod:`swishbench.kernels.numpy_runtime` (the definitions), as
compiled kernels that write into the runtime's buffers in place. Work is spread over
players (``prange``); a player's result does not depend on the batch it is in, on the
number of players or on the thread count: every kernel computes one player with the same
sequence of floating-point operations wherever it lands.

Precision: buffers (weights, offsets, positions, normals, textures) are of the runtime
dtype. Per-joint quaternion work (normalisation, drama, features, FK) runs in float64 and
is rounded once where it meets the buffers; the network (matrix products and
activations), the PCA decode, the skinning, the normals, the key distances and the
texture blend run in the runtime dtype.

Floating-point flags: kernels use ``fastmath={"contract"}`` (fused multiply-add allowed,
no reassociation, NaN/inf semantics kept), except :func:`select`, whose per-key distance
reduction may also be reassociated (vectorised) -- the ranking is unchanged up to
rounding and identical keys still tie to the lowest index.

Serial twins: each parallel kernel also exists as ``<name>_serial`` (:data:`SERIAL`), the
same Python body compiled without ``parallel`` (``prange`` is then ``range``), which runs
on the calling thread. Small work runs there: waking a sleeping thread pool (OpenMP
PASSIVE) costs 50-80 us a parallel region on the machines measured, more than the work.
Every player is computed by the same sequence of operations either way, so the twins
write the same bits (tests/test_numba_runtime.py). A twin is compiled on its first call
only, so a runtime that never picks it never compiles it.

SIMD lanes: from 16 players, inference and the deform run as :func:`inference_lanes` and
:func:`deform_lanes`, which compute LANES players at once with explicit vector IR
(section "explicit SIMD"), again with each player's own sequence of operations: the same
bits as :func:`inference`, and :func:`pca_decode` then :func:`skin_normals`. Below 16,
the per-player kernels take explicit vectors where scalar code is bound by its loads and
stores: a face's corners as 4-wide (x, y, z) vectors (:func:`face_normal_add_xyz`), a
player's (N, 3) rows split by component and back (:func:`rest_plus_offsets`,
:func:`rows_to_vertices`, :func:`rows_by_component`), and a normal-map block's row as one
vector blend (:func:`run_blend`), each lane doing the scalar code's operations.

Activations are computed branch-free so the loops vectorise: ``exp``/``expm1`` by a
polynomial with exact power-of-two scaling (:func:`_expm1`: about 1 ulp in float64,
2 ulp in float32), ``tanh`` and ``silu`` from it; ``gelu`` uses the exact ``math.erf``
(scalar, so the gelu network is the slow one).
"""

from __future__ import annotations

import math
import types as pytypes

import numpy as np
from llvmlite import ir
from numba import config, get_num_threads, njit, prange, types
from numba.core import cgutils
from numba.experimental import structref
from numba.extending import intrinsic, overload

ACTIVATIONS = {"elu": 0, "relu": 1, "gelu": 2, "tanh": 3, "silu": 4}
_CONTRACT = {"contract"}
_REDUCE = {"contract", "reassoc"}
_LN2_HI_64, _LN2_LO_64 = 6.93147180369123816490e-01, 1.90821492927058770002e-10


def activation_code(name: str) -> int:
    """Integer code of an activation name (resolved on the host, outside the kernels)."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation '{name}'; choose elu, relu, gelu, tanh or silu") from None


# ----------------------------------------------------------------------------- exp / expm1
@intrinsic
def _pow2(typingctx, n):
    """2**n of an integer-valued float ``n`` in the normal range, of the type of ``n``:
    integer add + shift into the exponent field (pure LLVM, so loops using it vectorise)."""
    if n == types.float32:
        ity, shift, bias = ir.IntType(32), 23, 127
    elif n == types.float64:
        ity, shift, bias = ir.IntType(64), 52, 1023
    else:
        return None

    def codegen(context, builder, signature, args):
        i = builder.fptosi(args[0], ity)
        i = builder.shl(builder.add(i, ir.Constant(ity, bias)), ir.Constant(ity, shift))
        return builder.bitcast(i, args[0].type)

    return n(n), codegen


def _expm1(x):
    """exp(x) - 1, vectorisable; x clamped to the finite range of exp (float32 / float64).

    This Python body serves interpreted calls; compiled code uses the overload below."""
    return np.expm1(x)


@overload(_expm1, jit_options={"fastmath": _CONTRACT, "error_model": "numpy"}, inline="always")
def _expm1_impl(x):
    if x == types.float32:
        f = np.float32

        def impl(x):
            x = min(max(x, f(-87.0)), f(88.0))
            n = np.floor(x * f(1.44269504) + f(0.5))
            r = (x - n * f(0.693359375)) - n * f(-2.12194440e-4)  # Cody-Waite, |r| <= ln2/2
            # exp(r) - 1, Taylor to r^7 (Horner)
            p = f(1 / 5040)
            p = f(1 / 720) + r * p
            p = f(1 / 120) + r * p
            p = f(1 / 24) + r * p
            p = f(1 / 6) + r * p
            p = f(0.5) + r * p
            p = f(1.0) + r * p
            p = r * p
            s = _pow2(n)
            return p * s + (s - f(1.0))  # exact (p) when n == 0: no cancellation near 0

        return impl
    if x == types.float64:

        def impl(x):
            x = min(max(x, -708.0), 709.0)
            n = np.floor(x * 1.4426950408889634 + 0.5)
            r = (x - n * _LN2_HI_64) - n * _LN2_LO_64
            # exp(r) - 1, Taylor to r^12 (Horner)
            p = 1 / 479001600
            p = 1 / 39916800 + r * p
            p = 1 / 3628800 + r * p
            p = 1 / 362880 + r * p
            p = 1 / 40320 + r * p
            p = 1 / 5040 + r * p
            p = 1 / 720 + r * p
            p = 1 / 120 + r * p
            p = 1 / 24 + r * p
            p = 1 / 6 + r * p
            p = 0.5 + r * p
            p = 1.0 + r * p
            p = r * p
            s = _pow2(n)
            return p * s + (s - 1.0)

        return impl
    return None


@njit(cache=True, fastmath=_CONTRACT, error_model="numpy")
def _activate(h, rows, cols, act):
    """In place on h[:rows, :cols]: one loop per activation, branch-free inside."""
    zero, two = h.dtype.type(0.0), h.dtype.type(2.0)  # of h's dtype: no float64 promotion
    if act == 0:  # elu
        for b in range(rows):
            for o in range(cols):
                v = h[b, o]
                e = _expm1(min(v, zero))
                h[b, o] = v if v > zero else e
    elif act == 1:  # relu
        for b in range(rows):
            for o in range(cols):
                h[b, o] = max(h[b, o], zero)
    elif act == 2:  # gelu, exact (erf) form
        for b in range(rows):
            for o in range(cols):
                v = float(h[b, o])
                h[b, o] = 0.5 * v * (1.0 + math.erf(v / math.sqrt(2.0)))
    elif act == 3:  # tanh = expm1(2x) / (expm1(2x) + 2)
        for b in range(rows):
            for o in range(cols):
                e = _expm1(two * h[b, o])
                h[b, o] = e / (e + two)
    else:  # silu = x / (1 + exp(-x))
        for b in range(rows):
            for o in range(cols):
                v = h[b, o]
                h[b, o] = v / (two + _expm1(-v))


# ----------------------------------------------------------------------------- explicit SIMD
# LLVM vector IR over LANES players at once (numba intrinsics). Why: numba's loop vectoriser
# does not vectorise the deform's one-lane-per-player loops -- a loop of a constant 16 trips is
# fully unrolled before the vectoriser sees it (and numba keeps LLVM's SLP vectoriser off), and
# with a run-time trip count the alias checks between its ~18 row pointers send it back to
# scalar code. These emit <LANES x float> loads, arithmetic and stores with the scalar kernels'
# `contract` flag, so each lane rounds as the scalar code does (the same bits, tested). A
# "lanes" array is (rows..., LANES), C-contiguous; no bounds checks (the runtime sizes every
# array, and the model's face and weld indices are validated on load). They live in this file
# because numba's on-disk cache notices changes to a kernel's own source file only: a kernel
# calling an intrinsic of another module would keep stale machine code when that module changed.

#: players a block computes together: 16 float32 are one AVX-512 register, two AVX2 ones
LANES = 16
_FLAGS = ("contract",)  # the scalar kernels' fastmath={"contract"}


def _float_array(a, ndim) -> bool:
    """A C-contiguous float array of ``ndim`` dimensions (what the intrinsics index flat)."""
    return isinstance(a, types.Array) and a.ndim == ndim and a.layout == "C" and isinstance(a.dtype, types.Float)


def _float_args(*specs) -> bool:
    """(array type, ndim) pairs: C-contiguous float arrays of those ranks and one dtype."""
    return all(_float_array(a, n) for a, n in specs) and len({a.dtype for a, _ in specs}) == 1


def _float_arrays(*arrays) -> bool:
    """C-contiguous 3-d float arrays of one dtype."""
    return _float_args(*((a, 3) for a in arrays))


def _mask(ks) -> ir.Constant:
    ks = list(ks)
    return ir.Constant(ir.VectorType(ir.IntType(32), len(ks)), ks)


class _Arrays:
    """The codegen side of a few array arguments: data pointers, shapes, typed vector loads
    and stores at flat element offsets."""

    def __init__(self, context, builder, sig, args):
        self.context, self.builder = context, builder
        self.intp = context.get_value_type(types.intp)
        self.sig, self.args = sig, args

    def array(self, k):
        return self.context.make_array(self.sig.args[k])(self.context, self.builder, self.args[k])

    def dim(self, arr, d):
        return self.builder.extract_value(arr.shape, d)

    def index(self, k):
        return self.context.cast(self.builder, self.args[k], self.sig.args[k], types.intp)

    def const(self, value):
        return ir.Constant(self.intp, value)

    def vector_type(self, k, width=LANES):
        return ir.VectorType(self.context.get_value_type(self.sig.args[k].dtype), width)

    def _ptr(self, arr, offset, vty):
        return self.builder.bitcast(self.builder.gep(arr.data, [offset], inbounds=True), vty.as_pointer())

    def load(self, arr, offset, vty):
        return self.builder.load(self._ptr(arr, offset, vty), align=self.context.get_abi_alignment(vty.element))

    def store(self, value, arr, offset):
        vty = value.type
        self.builder.store(value, self._ptr(arr, offset, vty), align=self.context.get_abi_alignment(vty.element))

    def prefetch_for_write(self, arr, offset):
        """A write prefetch of ``arr``'s element at ``offset`` (``llvm.prefetch``), kept in all
        cache levels.

        What it is for here: the loop holding it is one LLVM's loop access analysis gives
        up on at once (a call that may touch memory and is not a load or store). That
        analysis, which loop-load elimination runs on every innermost loop, is quadratic in
        a loop's memory accesses: :func:`lanes_to_vertices` puts 48 vector loads and 48
        stores in its caller's loop, and at its three call sites in :func:`deform_lanes`
        the analysis took ~3.5 s of an ~11 s compile (dev VM, AMD EPYC). It finds nothing
        to do in such loops (explicit vectors, stores to outputs no load reads back).
        Tried and not kept: ``llvm.sideeffect`` (the analysis ignores it), the stores as
        masked stores (AMD's masked stores are microcoded: the deform 30 % slower), the
        body as a function of its own (a call per 16 vertices: 6-9 % slower). The prefetch
        (of the first output row, about to be stored) costs nothing measurable."""
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            self.builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]), "llvm.prefetch.p0")
        ptr = self.builder.bitcast(self.builder.gep(arr.data, [offset], inbounds=True), i8p)
        self.builder.call(fn, [ptr, ir.Constant(i32, 1), ir.Constant(i32, 3), ir.Constant(i32, 1)])

    def lanes_offset(self, rows, c, i):
        """Flat offset of row i of component c in a (3, rows, LANES) array."""
        b = self.builder
        return b.mul(b.add(b.mul(self.const(c), rows), i), self.const(LANES))

    def scalar(self, arr, offset):
        return self.builder.load(self.builder.gep(arr.data, [offset], inbounds=True))

    def load_first(self, arr, offset, vty, count):
        """The ``count`` elements at ``offset`` in a vector of ``vty``, the rest zero: a
        masked load (one instruction under AVX-512), which reads nothing past them."""
        mty = ir.VectorType(ir.IntType(1), vty.count)
        suffix = f"v{vty.count}{'f32' if isinstance(vty.element, ir.FloatType) else 'f64'}.p0"
        ptr = self._ptr(arr, offset, vty)
        fn = cgutils.get_or_insert_function(
            self.builder.module, ir.FunctionType(vty, [ptr.type, ir.IntType(32), mty, vty]), "llvm.masked.load." + suffix)
        mask = ir.Constant(mty, [int(i < count) for i in range(vty.count)])
        align = ir.Constant(ir.IntType(32), self.context.get_abi_alignment(vty.element))
        return self.builder.call(fn, [ptr, align, mask, ir.Constant(vty, None)])

    def splat(self, value, width=LANES):
        """A vector of ``width`` copies of a scalar."""
        vty = ir.VectorType(value.type, width)
        one = self.builder.insert_element(ir.Constant(vty, ir.Undefined), value, ir.Constant(ir.IntType(32), 0))
        return self.builder.shuffle_vector(one, ir.Constant(vty, ir.Undefined), _mask([0] * width))

    def mul(self, u, v):
        return self.builder.fmul(u, v, flags=_FLAGS)

    def add(self, u, v):
        return self.builder.fadd(u, v, flags=_FLAGS)

    def sub(self, u, v):
        return self.builder.fsub(u, v, flags=_FLAGS)


def _transpose(builder, rows):
    """The transpose of a square block given as its rows (vectors of len(rows)): log2(n)
    stages of shufflevectors, each swapping the off-diagonal sub-blocks of half the size."""
    n, rows = len(rows), list(rows)
    half = n // 2
    while half >= 1:
        lo = _mask(k if not k & half else n + k - half for k in range(n))
        hi = _mask(k + half if not k & half else n + k for k in range(n))
        for i in range(n):
            if not i & half:
                ri, rj = rows[i], rows[i + half]
                rows[i], rows[i + half] = builder.shuffle_vector(ri, rj, lo), builder.shuffle_vector(ri, rj, hi)
        half //= 2
    return rows


@intrinsic
def decode_lanes(typingctx, wt, basis, mean, acc):
    """``acc[c, :] = mean[c] + sum_k wt[k, :] * basis[k, c]`` for every column c: the PCA
    decode of LANES players at once, wt (K, LANES) their weights, acc (C, LANES).

    Each lane sums its components in order, one fused multiply-add each, as
    :func:`pca_decode` does for a player (the same bits). Components go 8 at a time: their
    8 weight vectors stay in registers over a pass through the columns, and each column's
    basis value is one broadcast operand."""
    if not _float_args((wt, 2), (basis, 2), (mean, 1), (acc, 2)):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        wa, ba, ma, aa = (a.array(k) for k in range(4))
        vty = a.vector_type(0)
        k_total, cols = a.dim(wa, 0), a.dim(ba, 1)
        lanes = a.const(LANES)

        def passes(k0, width):
            """One pass over the columns with components k0 .. k0 + width - 1."""
            ws = [a.load(wa, builder.mul(builder.add(k0, a.const(i)), lanes), vty) for i in range(width)]
            first = builder.icmp_signed("==", k0, a.const(0))
            with cgutils.for_range(builder, cols) as loop:
                col = loop.index
                out = builder.mul(col, lanes)
                acc = builder.select(first, a.splat(a.scalar(ma, col)), a.load(aa, out, vty))
                for i in range(width):
                    row = builder.mul(builder.add(k0, a.const(i)), cols)
                    acc = a.add(acc, a.mul(ws[i], a.splat(a.scalar(ba, builder.add(row, col)))))
                a.store(acc, aa, out)

        n8 = builder.mul(builder.sdiv(k_total, a.const(8)), a.const(8))
        with cgutils.for_range_slice(builder, a.const(0), n8, a.const(8)) as (k0, _):
            passes(k0, 8)
        with cgutils.for_range_slice(builder, n8, k_total, a.const(1)) as (k0, _):
            passes(k0, 1)
        return context.get_dummy_value()

    return types.none(wt, basis, mean, acc), codegen


@intrinsic
def matvec_row(typingctx, src, wt, bias, dst):
    """``dst[o] = bias[o] + sum_i src[i] * wt[i, o]`` for one player (a network layer, wt
    (in, out) with ``out`` a multiple of LANES): :func:`_layer`'s sums for ``rows == 1``,
    each output accumulating its inputs in index order with one fused multiply-add each (the
    same bits). Outputs go 8 vectors (128 at float32) at a time, held in registers over the
    inputs, each input one broadcast: the loop :func:`_layer` compiles to loads and stores
    its outputs every 8 inputs behind run-time alias checks, 1.15 us for the 22.5 k
    multiply-adds of the default network on the dev VM (Zen 5)."""
    if not _float_args((src, 1), (wt, 2), (bias, 1), (dst, 1)):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        sa, wa, ba, da = (a.array(k) for k in range(4))
        vty = a.vector_type(1)
        nin, nout = a.dim(wa, 0), a.dim(wa, 1)

        def group(o0, count):
            """Outputs o0 .. o0 + count * LANES - 1, ``count`` vectors in registers."""
            accs = [a.load(ba, builder.add(o0, a.const(j * LANES)), vty) for j in range(count)]
            slots = [cgutils.alloca_once_value(builder, acc) for acc in accs]
            with cgutils.for_range(builder, nin) as loop:
                x = a.splat(a.scalar(sa, loop.index))
                row = builder.add(builder.mul(loop.index, nout), o0)
                for j, slot in enumerate(slots):
                    w = a.load(wa, builder.add(row, a.const(j * LANES)), vty)
                    builder.store(a.add(builder.load(slot), a.mul(x, w)), slot)
            for j, slot in enumerate(slots):
                a.store(builder.load(slot), da, builder.add(o0, a.const(j * LANES)))

        # groups of 8 vectors while they last, then one of 4, 2, 1 for the rest
        block = a.const(8 * LANES)
        full = builder.mul(builder.sdiv(nout, block), block)
        with cgutils.for_range_slice(builder, a.const(0), full, block) as (o0, _):
            group(o0, 8)
        done = full
        for count in (4, 2, 1):
            size = a.const(count * LANES)
            fits = builder.icmp_signed("<=", builder.add(done, size), nout)
            with builder.if_then(fits):
                group(done, count)
            done = builder.select(fits, builder.add(done, size), done)
        return context.get_dummy_value()

    return types.none(src, wt, bias, dst), codegen


@intrinsic
def skin_lanes(typingctx, offsets, rest_t, skin_t, coef, posed):
    """Linear blend skinning of LANES players at once: ``posed[a, v, :] = sum_j
    skin_t[j, v] (C[a, j, :3] . x + C[a, j, 3])`` with x = rest_t[:, v] + offsets[v, :, :]:
    offsets (N, 3, LANES), coef (3, 5, 4, LANES) each lane's FK rows and translations in
    the compute dtype, posed (3, N, LANES). The operations, their order and operands are
    :func:`_skin_player`'s, lane by lane (the same bits). One pass per output component:
    its 20 coefficient vectors stay in registers over the vertices."""
    if not (_float_array(offsets, 3) and _float_array(rest_t, 2) and _float_array(skin_t, 2)
            and _float_array(coef, 4) and _float_array(posed, 3)
            and offsets.dtype == rest_t.dtype == skin_t.dtype == coef.dtype == posed.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        oa, ra, sa, ca, pa = (a.array(k) for k in range(5))
        vty = a.vector_type(0)
        n = a.dim(pa, 1)
        lanes = a.const(LANES)
        for comp in range(3):
            c = [[a.load(ca, a.const(((comp * 5 + j) * 4 + i) * LANES), vty) for i in range(4)] for j in range(5)]
            with cgutils.for_range(builder, n) as loop:
                v = loop.index
                xyz = []
                for d in range(3):
                    rest = a.splat(a.scalar(ra, builder.add(builder.mul(a.const(d), n), v)))
                    off = a.load(oa, builder.mul(builder.add(builder.mul(v, a.const(3)), a.const(d)), lanes), vty)
                    xyz.append(a.add(rest, off))
                x, y, z = xyz
                out = None
                for j in range(5):
                    cj = c[j]
                    t = a.add(a.add(a.add(a.mul(cj[0], x), a.mul(cj[1], y)), a.mul(cj[2], z)), cj[3])
                    sj = a.splat(a.scalar(sa, builder.add(builder.mul(a.const(j), n), v)))
                    term = a.mul(sj, t)
                    out = term if out is None else a.add(out, term)
                a.store(out, pa, builder.mul(builder.add(builder.mul(a.const(comp), n), v), lanes))
        return context.get_dummy_value()

    return types.none(offsets, rest_t, skin_t, coef, posed), codegen


@intrinsic
def face_normal_add(typingctx, posed, sums, i0, i1, i2, g0, g1, g2):
    """Face (i0, i1, i2)'s edge cross product ``(p1 - p0) x (p2 - p0)`` added to the sums of
    ids g0, g1 then g2 (in that order: equal ids add twice, as the scalar code), for every
    lane: ``posed`` (3, N, LANES) positions, ``sums`` (3, ids, LANES)."""
    if not _float_arrays(posed, sums):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        pa, sa, vty = a.array(0), a.array(1), a.vector_type(0)
        corner, ids = [a.index(k) for k in (2, 3, 4)], [a.index(k) for k in (5, 6, 7)]
        x = [[a.load(pa, a.lanes_offset(a.dim(pa, 1), c, i), vty) for c in range(3)] for i in corner]

        sub, mul = a.sub, a.mul
        ax, ay, az = (sub(x[1][c], x[0][c]) for c in range(3))
        bx, by, bz = (sub(x[2][c], x[0][c]) for c in range(3))
        normal = (sub(mul(ay, bz), mul(az, by)), sub(mul(az, bx), mul(ax, bz)), sub(mul(ax, by), mul(ay, bx)))
        for g in ids:
            for c in range(3):
                off = a.lanes_offset(a.dim(sa, 1), c, g)
                a.store(a.add(a.load(sa, off, vty), normal[c]), sa, off)
        return context.get_dummy_value()

    return types.none(posed, sums, i0, i1, i2, g0, g1, g2), codegen


@intrinsic
def face_normal_add_xyz(typingctx, positions, sums, i0, i1, i2, g0, g1, g2):
    """One player's face (i0, i1, i2): its edge cross product ``(p1 - p0) x (p2 - p0)``
    added to the sums of ids g0, g1 then g2 (in that order, as :func:`face_normal_add`):
    ``positions`` (N, 3), ``sums`` (ids, 4) (the fourth column collects zeros).

    A corner is one masked 4-wide load and the cross product two shuffles of each edge,
    lane c computing component c as the scalar code does (the same bits, tested): 12 loads
    and 3 stores a face where scalar code takes 24 loads and 9 stores (one player's 1920
    faces 6.4 -> 3.8 us on one dev-VM thread, float32)."""
    if not (_float_array(positions, 2) and _float_array(sums, 2) and positions.dtype == sums.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        pa, sa, vty = a.array(0), a.array(1), a.vector_type(0, 4)
        corner, ids = [a.index(k) for k in (2, 3, 4)], [a.index(k) for k in (5, 6, 7)]
        p0, p1, p2 = (a.load_first(pa, builder.mul(i, a.const(3)), vty, 3) for i in corner)
        edge_a, edge_b = a.sub(p1, p0), a.sub(p2, p0)
        undef = ir.Constant(vty, ir.Undefined)

        def rotate(v, order):  # (v[order[0]], v[order[1]], v[order[2]], v[3])
            return builder.shuffle_vector(v, undef, _mask(list(order) + [3]))

        yzx, zxy = (1, 2, 0), (2, 0, 1)
        normal = a.sub(a.mul(rotate(edge_a, yzx), rotate(edge_b, zxy)),
                       a.mul(rotate(edge_a, zxy), rotate(edge_b, yzx)))
        for g in ids:
            off = builder.mul(g, a.const(4))
            a.store(a.add(a.load(sa, off, vty), normal), sa, off)
        return context.get_dummy_value()

    return types.none(positions, sums, i0, i1, i2, g0, g1, g2), codegen


@intrinsic
def rows_by_component(typingctx, sums, g0, by_component):
    """``by_component[c, g0 + j] = sums[g0 + j, c]`` for c < 3 and j < LANES: sums (ids, 4)
    of :func:`face_normal_add_xyz` to (3, columns) rows, where the normalising loop
    vectorises (one loop over 1000 ids: 1.8 us in place in (ids, 4) rows, 0.4 us in rows
    by component, dev VM). Four LANES-wide loads, and each row is two shuffles of their
    pairs and one of the halves."""
    if not (_float_array(sums, 2) and _float_array(by_component, 2) and sums.dtype == by_component.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        sa, ba, vty = a.array(0), a.array(2), a.vector_type(0)
        g0 = a.index(1)
        per = LANES // 4  # ids a vector holds
        src = [a.load(sa, builder.mul(builder.add(g0, a.const(per * i)), a.const(4)), vty) for i in range(4)]
        cols = a.dim(ba, 1)
        for c in range(3):
            pair = _mask(list(range(c, 2 * LANES, 4)))
            lo, hi = builder.shuffle_vector(src[0], src[1], pair), builder.shuffle_vector(src[2], src[3], pair)
            row = builder.shuffle_vector(lo, hi, _mask(range(LANES)))
            a.store(row, ba, builder.add(builder.mul(a.const(c), cols), g0))
        return context.get_dummy_value()

    return types.none(sums, g0, by_component), codegen


def _pick(builder, vectors, elements):
    """The vector of ``elements`` (indices into the concatenation of three equal-length
    ``vectors``) by two shufflevectors: the first two vectors' picks, then the third's."""
    width = len(elements)
    first = builder.shuffle_vector(vectors[0], vectors[1], _mask(
        [e if e < 2 * width else 0 for e in elements]))
    if all(e < 2 * width for e in elements):
        return first
    return builder.shuffle_vector(first, vectors[2], _mask(
        [i if e < 2 * width else width + e - 2 * width for i, e in enumerate(elements)]))


@intrinsic
def rest_plus_offsets(typingctx, offsets, rest_t, xyz, v0):
    """``xyz[c, v0 + j] = rest_t[c, v0 + j] + offsets[3 (v0 + j) + c]`` for c < 3 and j <
    LANES: one player's offsets (N, 3) flat, split by component. Three LANES-wide loads,
    each component two shuffles of them (a scalar loop of 3 strided loads a vertex: 0.87 us
    for 1025 vertices on the dev VM)."""
    if not (_float_array(offsets, 1) and _float_array(rest_t, 2) and _float_array(xyz, 2)
            and offsets.dtype == rest_t.dtype == xyz.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        oa, ra, xa, vty = a.array(0), a.array(1), a.array(2), a.vector_type(0)
        v0 = a.index(3)
        start = builder.mul(v0, a.const(3))
        src = [a.load(oa, builder.add(start, a.const(LANES * i)), vty) for i in range(3)]
        n_rest, n_xyz = a.dim(ra, 1), a.dim(xa, 1)
        for c in range(3):
            comp = _pick(builder, src, list(range(c, 3 * LANES, 3)))  # element e of the three vectors
            rest = a.load(ra, builder.add(builder.mul(a.const(c), n_rest), v0), vty)
            a.store(a.add(rest, comp), xa, builder.add(builder.mul(a.const(c), n_xyz), v0))
        return context.get_dummy_value()

    return types.none(offsets, rest_t, xyz, v0), codegen


@intrinsic
def rows_to_vertices(typingctx, rows, v0, out):
    """``out[3 (v0 + j) + c] = rows[c, v0 + j]`` for c < 3 and j < LANES: one player's
    positions (3, N) by component to (N, 3) flat. Three LANES-wide loads, each output
    vector two shuffles of them, three contiguous stores (a scalar loop: 0.5 us for 1025
    vertices on the dev VM)."""
    if not (_float_array(rows, 2) and _float_array(out, 1) and rows.dtype == out.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        ra, oa, vty = a.array(0), a.array(2), a.vector_type(0)
        v0 = a.index(1)
        n_rows = a.dim(ra, 1)
        src = [a.load(ra, builder.add(builder.mul(a.const(c), n_rows), v0), vty) for c in range(3)]
        start = builder.mul(v0, a.const(3))
        for i in range(3):
            # output element e = 3 j + c is element LANES c + j of the three rows
            picks = [LANES * (e % 3) + e // 3 for e in range(LANES * i, LANES * (i + 1))]
            a.store(_pick(builder, src, picks), oa, builder.add(start, a.const(LANES * i)))
        return context.get_dummy_value()

    return types.none(rows, v0, out), codegen


@intrinsic
def lanes_to_vertices(typingctx, lanes, vertex_major, ids, by_id, v0, out, p0, n_players):
    """``out[p0 + l, v0 + j, :] = lanes[:, r_j, l]`` for lanes l < n_players and j < LANES,
    where r_j = ids[v0 + j] if by_id else v0 + j: lanes (3, rows, LANES), or (rows, 3,
    LANES) if vertex_major; out (P, N, 3).

    A player's output here is 3 * LANES contiguous values, element 3 j + c = lanes[c, r_j,
    l]: the 3 * LANES source vectors taken in that order (vertex-major) are a (3 LANES) x
    LANES matrix whose transpose is the output, i.e. three LANES x LANES transposes whose
    rows a player stores as they are: no interleaving shuffles (a third fewer than
    transposing each component and interleaving: positions out 0.97 -> 0.65 us a player on
    one dev-VM thread)."""
    if not (_float_arrays(lanes, out) and isinstance(ids, types.Array)):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        la, ia, oa = a.array(0), a.array(2), a.array(5)
        vty = a.vector_type(0)
        vertex_major = context.cast(builder, args[1], sig.args[1], types.boolean)
        by_id = context.cast(builder, args[3], sig.args[3], types.boolean)
        v0, p0, n_players = a.index(4), a.index(6), a.index(7)
        n_rows, n_out = a.dim(la, 1), a.dim(oa, 1)
        rows = []
        for j in range(LANES):
            v = builder.add(v0, a.const(j))
            g = builder.load(builder.gep(ia.data, [v], inbounds=True))
            rows.append(builder.select(by_id, context.cast(builder, g, sig.args[2].dtype, types.intp), v))

        def offset(c, r):
            vm = builder.mul(builder.add(builder.mul(r, a.const(3)), a.const(c)), a.const(LANES))
            return builder.select(vertex_major, vm, a.lanes_offset(n_rows, c, r))

        src = [a.load(la, offset(e % 3, rows[e // 3]), vty) for e in range(3 * LANES)]
        blocks = [_transpose(builder, src[b * LANES:(b + 1) * LANES]) for b in range(3)]
        for lane in range(LANES):
            with builder.if_then(builder.icmp_signed("<", a.const(lane), n_players)):
                start = builder.mul(builder.add(builder.mul(builder.add(p0, a.const(lane)), n_out), v0), a.const(3))
                for b in range(3):
                    a.store(blocks[b][lane], oa, builder.add(start, a.const(b * LANES)))
        # keeps LLVM's loop access analysis off the caller's loop (seconds of compile, see there)
        a.prefetch_for_write(oa, builder.mul(builder.add(builder.mul(p0, n_out), v0), a.const(3)))
        return context.get_dummy_value()

    return types.none(lanes, vertex_major, ids, by_id, v0, out, p0, n_players), codegen


#: values in a row of one normal-map block, for the vector copy and blend (b = 4: 4 texels x 2)
RUN = 8


@intrinsic
def run_blend(typingctx, src, s0, dst, d0, keep, decay, blend):
    """``dst[d0:d0 + RUN] = keep * src[s0:s0 + RUN] + decay * dst[d0:d0 + RUN]`` if blend,
    else a copy of the source: 1-D arrays of one float dtype, keep and decay of theirs.

    One vector load, multiply-add and store for a block's row, lane by lane the operations of
    unpack's scalar blend (the same bits): written as a loop of RUN it compiles to RUN scalar
    copies (LLVM cannot prove the source and the texture apart), store-bound at ~8 cycles a
    row."""
    if not (_float_array(src, 1) and _float_array(dst, 1) and src.dtype == dst.dtype
            and keep == dst.dtype and decay == dst.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        sa, da, vty = a.array(0), a.array(2), a.vector_type(0, RUN)
        s0, d0 = a.index(1), a.index(3)
        value = a.load(sa, s0, vty)
        on = context.cast(builder, args[6], sig.args[6], types.boolean)
        with builder.if_then(on):
            keep, decay = a.splat(args[4], RUN), a.splat(args[5], RUN)
            # no contract flag: unpack is compiled without it, so its scalar blend rounds
            # both products (a fused multiply-add here would differ by an ulp)
            mixed = builder.fadd(builder.fmul(keep, value), builder.fmul(decay, a.load(da, d0, vty)))
            a.store(mixed, da, d0)
        with builder.if_then(builder.not_(on)):
            a.store(value, da, d0)
        return context.get_dummy_value()

    return types.none(src, s0, dst, d0, keep, decay, blend), codegen


# ----------------------------------------------------------------------------- quaternions
@njit(cache=True, error_model="numpy", inline="always")
def _quat_log(w, x, y, z):
    """Rotation vector (w >= 0 sign) of a unit quaternion, as numpy_runtime.quat_log."""
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 * math.atan2(s, w) / s if s > 1e-12 else 2.0
    return x * scale, y * scale, z * scale


@njit(cache=True, error_model="numpy", inline="always")
def _unit(q, j):
    """Joint ``j`` of quaternions q (4, 4), float64, normalised (as validate_rotations)."""
    w, x, y, z = float(q[j, 0]), float(q[j, 1]), float(q[j, 2]), float(q[j, 3])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


@njit(cache=True, error_model="numpy")
def _features(q, drama, fmin, fmax, fmean, fstd, z):
    """Normalised, clamped SwishNet input of one player's rotations q (4, 4) into z[:12]."""
    for j in range(4):
        w, x, y, zz = _unit(q, j)
        rx, ry, rz = _quat_log(w, x, y, zz)
        if drama != 1.0:  # scales the rotation vector, never re-wrapped (numpy_runtime.features)
            rx, ry, rz = drama * rx, drama * ry, drama * rz
        for c in range(3):
            k = 3 * j + c
            r = rx if c == 0 else (ry if c == 1 else rz)
            f = min(max(r, fmin[k]), fmax[k])
            z[k] = (f - fmean[k]) / fstd[k]


# ----------------------------------------------------------------------------- MLP
@njit(cache=True, fastmath=_CONTRACT, error_model="numpy", inline="always")
def _layer(src, dst, wt, bias, rows):
    """dst[:rows, :out] = src[:rows, :in] @ wt + bias, wt (in, out) (the transposed weight).

    Register blocking: 8 inputs at a time, 2 players at a time, the inner loop over
    contiguous outputs (vectorised); each output accumulates inputs in index order with
    one rounding per fused multiply-add, the same for every player.
    """
    nin, nout = wt.shape
    if rows == 1 and nout % LANES == 0:  # one player: its outputs held in registers
        matvec_row(src[0], wt, bias, dst[0])
        return
    for b in range(rows):
        for o in range(nout):
            dst[b, o] = bias[o]
    i = 0
    while i + 8 <= nin:
        b = 0
        while b + 2 <= rows:
            x0, x1, x2, x3 = src[b, i], src[b, i + 1], src[b, i + 2], src[b, i + 3]
            x4, x5, x6, x7 = src[b, i + 4], src[b, i + 5], src[b, i + 6], src[b, i + 7]
            y0, y1, y2, y3 = src[b + 1, i], src[b + 1, i + 1], src[b + 1, i + 2], src[b + 1, i + 3]
            y4, y5, y6, y7 = src[b + 1, i + 4], src[b + 1, i + 5], src[b + 1, i + 6], src[b + 1, i + 7]
            for o in range(nout):
                w0, w1, w2, w3 = wt[i, o], wt[i + 1, o], wt[i + 2, o], wt[i + 3, o]
                w4, w5, w6, w7 = wt[i + 4, o], wt[i + 5, o], wt[i + 6, o], wt[i + 7, o]
                dst[b, o] = (dst[b, o] + x0 * w0 + x1 * w1 + x2 * w2 + x3 * w3
                             + x4 * w4 + x5 * w5 + x6 * w6 + x7 * w7)
                dst[b + 1, o] = (dst[b + 1, o] + y0 * w0 + y1 * w1 + y2 * w2 + y3 * w3
                                 + y4 * w4 + y5 * w5 + y6 * w6 + y7 * w7)
            b += 2
        while b < rows:
            x0, x1, x2, x3 = src[b, i], src[b, i + 1], src[b, i + 2], src[b, i + 3]
            x4, x5, x6, x7 = src[b, i + 4], src[b, i + 5], src[b, i + 6], src[b, i + 7]
            for o in range(nout):
                dst[b, o] = (dst[b, o] + x0 * wt[i, o] + x1 * wt[i + 1, o] + x2 * wt[i + 2, o]
                             + x3 * wt[i + 3, o] + x4 * wt[i + 4, o] + x5 * wt[i + 5, o]
                             + x6 * wt[i + 6, o] + x7 * wt[i + 7, o])
            b += 1
        i += 8
    while i < nin:
        for b in range(rows):
            x0 = src[b, i]
            for o in range(nout):
                dst[b, o] = dst[b, o] + x0 * wt[i, o]
        i += 1


@njit(cache=True, parallel=True, fastmath=_CONTRACT, error_model="numpy")
def inference(rot, out, drama, fmin, fmax, fmean, fstd, wts, biases, act, scale, scratch, z):
    """PCA weights out (P, K) of rotations rot (P, 4, 4).

    ``wts``/``biases``: tuples of the layers' transposed weights (in, out) and biases, of
    out's dtype; ``act``: :data:`ACTIVATIONS` code of the hidden layers; ``scale``: the
    model's weight_scale. Players go in blocks (the weights stay in cache over a block):
    ``scratch`` (blocks, 2, block, widest layer) of out's dtype holds a block's
    activations, ``z`` (blocks, 12) float64 its features.
    """
    p_total = rot.shape[0]
    block = scratch.shape[2]
    n_blocks = (p_total + block - 1) // block
    layers = len(wts)
    for blk in prange(n_blocks):
        p0 = blk * block
        rows = min(block, p_total - p0)
        src, dst = scratch[blk, 0], scratch[blk, 1]
        for b in range(rows):
            _features(rot[p0 + b], drama, fmin, fmax, fmean, fstd, z[blk])
            for k in range(12):
                src[b, k] = z[blk, k]
        for k in range(layers):
            _layer(src, dst, wts[k], biases[k], rows)
            if k < layers - 1:
                _activate(dst, rows, wts[k].shape[1], act)
            src, dst = dst, src
        for b in range(rows):
            for o in range(out.shape[1]):
                out[p0 + b, o] = src[b, o] * scale


@njit(cache=True, parallel=True, fastmath=_CONTRACT, error_model="numpy")
def inference_lanes(rot, out, drama, fmin, fmax, fmean, fstd, wts, biases, act, scale, acts, z):
    """:func:`inference` of ``LANES`` players at once, the same bits.

    A layer of a block of LANES players is the PCA decode's product (:func:`decode_lanes`:
    ``acts[k + 1][o, :] = bias[o] + sum_i acts[k][i, :] * wt[i, o]``, inputs summed in
    order with one fused multiply-add each, as :func:`_layer`), its activation one flat
    vectorised loop. ``acts``: one (chunks, width, LANES) array per layer boundary (the
    features, each hidden layer, the output), ``z`` (chunks, 12) float64 features.
    Blocks (the last one's missing lanes repeat its last player and are not written) are
    split over the chunks in contiguous ranges.
    """
    p_total = rot.shape[0]
    chunks = z.shape[0]
    layers = len(wts)
    n_blocks = (p_total + LANES - 1) // LANES
    for ch in prange(chunks):
        b0 = ch * n_blocks // chunks
        b1 = (ch + 1) * n_blocks // chunks
        feats = acts[0][ch]
        for blk in range(b0, b1):
            pa = blk * LANES
            n_players = min(LANES, p_total - pa)
            for lane in range(LANES):
                _features(rot[pa + min(lane, n_players - 1)], drama, fmin, fmax, fmean, fstd, z[ch])
                for k in range(12):
                    feats[k, lane] = z[ch, k]
            for k in range(layers):
                dst = acts[k + 1][ch]
                decode_lanes(acts[k][ch], wts[k], biases[k], dst)
                if k < layers - 1:
                    flat = dst.reshape(1, -1)
                    # rows as flat.shape[0], not a literal 1: numba would compile _activate
                    # again for Literal[int](1) (1.2 s) beside inference's int64 rows
                    _activate(flat, flat.shape[0], flat.shape[1], act)
            res = acts[layers][ch]
            for lane in range(n_players):
                for o in range(out.shape[1]):
                    out[pa + lane, o] = res[o, lane] * scale


# ----------------------------------------------------------------------------- deform
@njit(cache=True, error_model="numpy", inline="always")
def _skinning_transforms(q, heights, R, t):
    """Forward kinematics of the spine chain (as rig.Skeleton.world_transforms): skinning
    rotations R (5, 3, 3) and translations t (5, 3), float64, of local rotations q (4, 4)."""
    for a in range(3):
        for c in range(3):
            R[0, a, c] = 1.0 if a == c else 0.0
        t[0, a] = 0.0
    # world_pos, world_rot of the current joint
    px, py, pz = 0.0, heights[0], 0.0
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    for j in range(1, 5):
        d = heights[j] - heights[j - 1]  # rest[j] - rest[j - 1] = (0, d, 0)
        px, py, pz = px + m01 * d, py + m11 * d, pz + m21 * d
        w, x, y, z = _unit(q, j - 1)
        l00, l01, l02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        l10, l11, l12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        l20, l21, l22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = (
            m00 * l00 + m01 * l10 + m02 * l20, m00 * l01 + m01 * l11 + m02 * l21, m00 * l02 + m01 * l12 + m02 * l22,
            m10 * l00 + m11 * l10 + m12 * l20, m10 * l01 + m11 * l11 + m12 * l21, m10 * l02 + m11 * l12 + m12 * l22,
            m20 * l00 + m21 * l10 + m22 * l20, m20 * l01 + m21 * l11 + m22 * l21, m20 * l02 + m21 * l12 + m22 * l22,
        )
        R[j, 0, 0], R[j, 0, 1], R[j, 0, 2] = m00, m01, m02
        R[j, 1, 0], R[j, 1, 1], R[j, 1, 2] = m10, m11, m12
        R[j, 2, 0], R[j, 2, 1], R[j, 2, 2] = m20, m21, m22
        h = heights[j]  # t = world_pos - world_rot @ (0, h, 0)
        t[j, 0], t[j, 1], t[j, 2] = px - m01 * h, py - m11 * h, pz - m21 * h


@njit(cache=True, parallel=True, fastmath=_CONTRACT, error_model="numpy")
def pca_decode(weights, mean, basis, offsets, tile, player_chunks):
    """offsets (P, 3N) = mean + weights (P, K) @ basis (K, 3N), in the buffers' dtype.

    Parallel over tasks = (range of players) x (tile of ``tile`` columns): ``player_chunks``
    ranges times the column tiles (a wide basis is split by columns, and the tile of the
    basis stays in cache over the task's players; a narrow one by players). Inside, 8
    components at a time, 2 players at a time, in component order for every column: a
    player's offsets do not depend on the task split. Rows are taken as 1-D slices: that
    is what lets LLVM vectorise the inner loop (with 2-D indexing its alias checks give up).
    """
    p_total, k_total = weights.shape
    cols = basis.shape[1]
    n_tiles = (cols + tile - 1) // tile
    for task in prange(n_tiles * player_chunks):
        pc, tl = task // n_tiles, task % n_tiles
        pa = pc * p_total // player_chunks
        pb = (pc + 1) * p_total // player_chunks
        c0 = tl * tile
        c1 = min(cols, c0 + tile)
        n = c1 - c0
        for p in range(pa, pb):
            offsets[p, c0:c1] = mean[c0:c1]
        k = 0
        while k + 8 <= k_total:
            r0, r1, r2, r3 = basis[k, c0:c1], basis[k + 1, c0:c1], basis[k + 2, c0:c1], basis[k + 3, c0:c1]
            r4, r5, r6, r7 = basis[k + 4, c0:c1], basis[k + 5, c0:c1], basis[k + 6, c0:c1], basis[k + 7, c0:c1]
            p = pa
            while p + 2 <= pb:
                a0, a1, a2, a3 = weights[p, k], weights[p, k + 1], weights[p, k + 2], weights[p, k + 3]
                a4, a5, a6, a7 = weights[p, k + 4], weights[p, k + 5], weights[p, k + 6], weights[p, k + 7]
                q = p + 1
                b0, b1, b2, b3 = weights[q, k], weights[q, k + 1], weights[q, k + 2], weights[q, k + 3]
                b4, b5, b6, b7 = weights[q, k + 4], weights[q, k + 5], weights[q, k + 6], weights[q, k + 7]
                o, u = offsets[p, c0:c1], offsets[q, c0:c1]
                for c in range(n):
                    v0, v1, v2, v3, v4, v5, v6, v7 = r0[c], r1[c], r2[c], r3[c], r4[c], r5[c], r6[c], r7[c]
                    o[c] = o[c] + a0 * v0 + a1 * v1 + a2 * v2 + a3 * v3 + a4 * v4 + a5 * v5 + a6 * v6 + a7 * v7
                    u[c] = u[c] + b0 * v0 + b1 * v1 + b2 * v2 + b3 * v3 + b4 * v4 + b5 * v5 + b6 * v6 + b7 * v7
                p += 2
            while p < pb:
                a0, a1, a2, a3 = weights[p, k], weights[p, k + 1], weights[p, k + 2], weights[p, k + 3]
                a4, a5, a6, a7 = weights[p, k + 4], weights[p, k + 5], weights[p, k + 6], weights[p, k + 7]
                o = offsets[p, c0:c1]
                for c in range(n):
                    o[c] = (o[c] + a0 * r0[c] + a1 * r1[c] + a2 * r2[c] + a3 * r3[c]
                            + a4 * r4[c] + a5 * r5[c] + a6 * r6[c] + a7 * r7[c])
                p += 1
            k += 8
        while k < k_total:
            r0 = basis[k, c0:c1]
            for p in range(pa, pb):
                a0 = weights[p, k]
                o = offsets[p, c0:c1]
                for c in range(n):
                    o[c] = o[c] + a0 * r0[c]
            k += 1


@njit(cache=True, fastmath=_CONTRACT, error_model="numpy", inline="always")
def _skin_player(q, off, rest_t, skin_t, heights, R, t, xyz, posed):
    """One player's linear blend skinning: posed (3, N) of rest + offsets ``off`` (N, 3) by
    the FK of its rotations q (4, 4) (``R``, ``t`` float64 scratch), in posed's dtype;
    ``xyz`` (3, N) scratch."""
    fl = xyz.dtype.type
    n = off.shape[0]
    s0, s1, s2, s3, s4 = skin_t[0], skin_t[1], skin_t[2], skin_t[3], skin_t[4]
    _skinning_transforms(q, heights, R, t)
    xs, ys, zs = xyz[0], xyz[1], xyz[2]
    n_full = n - n % LANES
    flat = off.reshape(-1)
    for v in range(0, n_full, LANES):
        rest_plus_offsets(flat, rest_t, xyz, v)
    for v in range(n_full, n):
        xs[v] = rest_t[0, v] + fl(off[v, 0])
        ys[v] = rest_t[1, v] + fl(off[v, 1])
        zs[v] = rest_t[2, v] + fl(off[v, 2])
    # posed_a = sum_j s_j (R_j[a] . x + t_j[a]), one output component per pass
    for a in range(3):
        c00, c01, c02, c03 = fl(R[0, a, 0]), fl(R[0, a, 1]), fl(R[0, a, 2]), fl(t[0, a])
        c10, c11, c12, c13 = fl(R[1, a, 0]), fl(R[1, a, 1]), fl(R[1, a, 2]), fl(t[1, a])
        c20, c21, c22, c23 = fl(R[2, a, 0]), fl(R[2, a, 1]), fl(R[2, a, 2]), fl(t[2, a])
        c30, c31, c32, c33 = fl(R[3, a, 0]), fl(R[3, a, 1]), fl(R[3, a, 2]), fl(t[3, a])
        c40, c41, c42, c43 = fl(R[4, a, 0]), fl(R[4, a, 1]), fl(R[4, a, 2]), fl(t[4, a])
        out = posed[a]
        for v in range(n):
            x, y, z = xs[v], ys[v], zs[v]
            out[v] = (s0[v] * (c00 * x + c01 * y + c02 * z + c03)
                      + s1[v] * (c10 * x + c11 * y + c12 * z + c13)
                      + s2[v] * (c20 * x + c21 * y + c22 * z + c23)
                      + s3[v] * (c30 * x + c31 * y + c32 * z + c33)
                      + s4[v] * (c40 * x + c41 * y + c42 * z + c43))


@njit(cache=True, parallel=True, fastmath=_CONTRACT, error_model="numpy")
def skin_normals(rot, offsets, rest_t, skin_t, heights, faces_t, weld_t, weld, positions, normals, xyz, posed,
                 unit, R, t):
    """positions, normals (P, N, 3) from offsets (P, N, 3) and rotations (P, 4, 4).

    Linear blend skinning by the FK of each player's pose (``rest_t`` (3, N) and
    ``skin_t`` (5, N) are the rest positions and skin weights, transposed), then
    area-weighted vertex normals: each face's normal (edge cross product) added to the weld
    ids of its three corners, in face order (so each id sums its faces in ascending order,
    as the reference does; :func:`face_normal_add_xyz`, from the positions just written),
    normalised, and copied to each vertex of the id. ``faces_t``
    (3, F) holds the faces' corners and ``weld_t`` (3, F) their weld ids, one row per
    corner (unit-stride reads); indices are unsigned (no wrap-around branch per gather).

    The skinning and normals run in the scratch's dtype, which the runtime makes its own:
    float32 halves the working set of a player (~150 KB of the L2) and doubles the SIMD
    lanes of the skinning and normalising (1-thread deform 15 -> 11.4 us per player at 93
    players on the dev VM), at ~3e-7 m and ~4e-6 in the normals from float64, a hundredth
    of the float32 tolerance. The FK (``R``, ``t``) stays float64: it is 5 joints. One
    thread adds a face to its ids, so the scatter has no write conflicts: contiguous ranges
    of players run in parallel, one per chunk of the scratch: ``xyz``, ``posed`` (chunks,
    3, N) rest+offset and skinned positions, ``unit`` (chunks, weld ids, 4), ``R``
    (chunks, 5, 3, 3) and ``t`` (chunks, 5, 3).

    Batches of at least :data:`LANES` players a thread take :func:`deform_lanes` instead
    (the same bits).
    """
    p_total, n = positions.shape[0], positions.shape[1]
    n_faces, n_ids = faces_t.shape[1], unit.shape[1]
    c0, c1, c2 = faces_t[0], faces_t[1], faces_t[2]
    w0, w1, w2 = weld_t[0], weld_t[1], weld_t[2]
    chunks = xyz.shape[0]
    fl = xyz.dtype.type  # the compute dtype
    zero, one, tiny = fl(0.0), fl(1.0), fl(1e-30)
    n_full, g_full = n - n % LANES, n_ids - n_ids % LANES  # vertices and ids in whole vectors
    for ch in prange(chunks):
        p0 = ch * p_total // chunks
        p1 = (ch + 1) * p_total // chunks
        sums = unit[ch]
        flat_sums = sums.reshape(-1)
        for p in range(p0, p1):
            _skin_player(rot[p], offsets[p], rest_t, skin_t, heights, R[ch], t[ch], xyz[ch], posed[ch])
            px, py, pz = posed[ch, 0], posed[ch, 1], posed[ch, 2]
            pos = positions[p]
            flat_pos = pos.reshape(-1)
            for v in range(0, n_full, LANES):
                rows_to_vertices(posed[ch], v, flat_pos)
            for v in range(n_full, n):
                pos[v, 0], pos[v, 1], pos[v, 2] = px[v], py[v], pz[v]
            for i in range(flat_sums.shape[0]):
                flat_sums[i] = zero
            for f in range(n_faces):
                face_normal_add_xyz(pos, sums, c0[f], c1[f], c2[f], w0[f], w1[f], w2[f])
            # the sums by component, in posed's rows (free once the positions are out)
            ux, uy, uz = px[:n_ids], py[:n_ids], pz[:n_ids]
            for g in range(0, g_full, LANES):
                rows_by_component(sums, g, posed[ch])
            for g in range(g_full, n_ids):
                ux[g], uy[g], uz[g] = sums[g, 0], sums[g, 1], sums[g, 2]
            for g in range(n_ids):
                nx, ny, nz = ux[g], uy[g], uz[g]
                inv = one / max(math.sqrt(nx * nx + ny * ny + nz * nz), tiny)
                ux[g], uy[g], uz[g] = nx * inv, ny * inv, nz * inv
            nrm = normals[p]
            for v in range(n):
                g = weld[v]
                nrm[v, 0], nrm[v, 1], nrm[v, 2] = ux[g], uy[g], uz[g]


@njit(cache=True, parallel=True, fastmath=_CONTRACT, error_model="numpy")
def deform_lanes(rot, weights, mean, basis, offsets, rest_t, skin_t, heights, faces_t, weld_t, weld, positions,
                 normals, wt, acc, coef, posed, unit, R, t):
    """The whole deform (:func:`pca_decode` then :func:`skin_normals`) of ``LANES`` players
    at once, the same bits.

    Per player, a face costs ~11 cycles in skin_normals: 24 scalar loads and 9 stores, the
    gathers not vectorised. Here a block of LANES players is one vector a value (explicit
    SIMD, above): the PCA decode into ``acc`` (chunks, N, 3, LANES) (their weights
    transposed into ``wt`` (chunks, K, LANES)), written out to ``offsets``; their FK rows
    into ``coef`` (chunks, 3, 5, 4, LANES); the skinning into ``posed`` (chunks, 3, N,
    LANES); each face then loads, crosses and adds whole vectors of lanes into ``unit``
    (chunks, 3, ids, LANES), and positions and normals go back to (P, N, 3) by transposes.
    Blocks (the last one's missing lanes repeat its last player and are not written) are
    split over the chunks in contiguous ranges; ``R``, ``t`` (chunks, 5, 3, 3), (chunks, 5,
    3) are the float64 FK scratch.
    """
    p_total, n = positions.shape[0], positions.shape[1]
    n_faces, k_total = faces_t.shape[1], weights.shape[1]
    c0, c1, c2 = faces_t[0], faces_t[1], faces_t[2]
    w0, w1, w2 = weld_t[0], weld_t[1], weld_t[2]
    chunks = posed.shape[0]
    fl = posed.dtype.type
    zero, one, tiny = fl(0.0), fl(1.0), fl(1e-30)
    n_blocks = (p_total + LANES - 1) // LANES
    n_full = n - n % LANES  # vertices in whole LANES-wide transposes
    for ch in prange(chunks):
        b0 = ch * n_blocks // chunks
        b1 = (ch + 1) * n_blocks // chunks
        lanes_acc, lanes_posed, sums, lanes_coef, lanes_wt = acc[ch], posed[ch], unit[ch], coef[ch], wt[ch]
        acc_cols = lanes_acc.reshape(3 * n, LANES)
        flat_sums = sums.reshape(-1)
        Rc, tc = R[ch], t[ch]
        for blk in range(b0, b1):
            pa = blk * LANES
            n_players = min(LANES, p_total - pa)
            for lane in range(LANES):
                p = pa + min(lane, n_players - 1)
                for k in range(k_total):
                    lanes_wt[k, lane] = weights[p, k]
                _skinning_transforms(rot[p], heights, Rc, tc)
                for a in range(3):
                    for j in range(5):
                        lanes_coef[a, j, 0, lane] = fl(Rc[j, a, 0])
                        lanes_coef[a, j, 1, lane] = fl(Rc[j, a, 1])
                        lanes_coef[a, j, 2, lane] = fl(Rc[j, a, 2])
                        lanes_coef[a, j, 3, lane] = fl(tc[j, a])
            decode_lanes(lanes_wt, basis, mean, acc_cols)
            for v0 in range(0, n_full, LANES):
                lanes_to_vertices(lanes_acc, True, weld, False, v0, offsets, pa, n_players)
            skin_lanes(lanes_acc, rest_t, skin_t, lanes_coef, lanes_posed)
            for i in range(flat_sums.size):  # one flat loop: a memset, not 48 scalar stores an id
                flat_sums[i] = zero
            for f in range(n_faces):
                face_normal_add(lanes_posed, sums, c0[f], c1[f], c2[f], w0[f], w1[f], w2[f])
            # one flat loop over ids x lanes (a 16-trip inner loop would be unrolled to scalars)
            ux, uy, uz = sums[0].reshape(-1), sums[1].reshape(-1), sums[2].reshape(-1)
            for i in range(ux.size):
                nx, ny, nz = ux[i], uy[i], uz[i]
                inv = one / max(math.sqrt(nx * nx + ny * ny + nz * nz), tiny)
                ux[i], uy[i], uz[i] = nx * inv, ny * inv, nz * inv
            for v0 in range(0, n_full, LANES):
                lanes_to_vertices(lanes_posed, False, weld, False, v0, positions, pa, n_players)
                lanes_to_vertices(sums, False, weld, True, v0, normals, pa, n_players)
            for lane in range(n_players):
                off, pos, nrm = offsets[pa + lane], positions[pa + lane], normals[pa + lane]
                for v in range(n_full, n):
                    g = weld[v]
                    for c in range(3):
                        off[v, c] = lanes_acc[v, c, lane]
                        pos[v, c] = lanes_posed[c, v, lane]
                        nrm[v, c] = sums[c, g, lane]


# ----------------------------------------------------------------------------- select
@njit(cache=True, parallel=True, fastmath=_REDUCE, error_model="numpy")
def select(weights, keys, index):
    """index (P,) of the nearest key (squared Euclidean; ties -> lowest index)."""
    m_total, k_total = keys.shape
    for p in prange(weights.shape[0]):
        best = np.inf
        arg = 0
        for m in range(m_total):
            d = weights.dtype.type(0.0)
            for k in range(k_total):
                e = weights[p, k] - keys[m, k]
                d += e * e
            if d < best:
                best = d
                arg = m
        index[p] = arg


# ----------------------------------------------------------------------------- unpack
@njit(cache=True, parallel=True, error_model="numpy")
def unpack(index, decoded, vq_indices, decay, textures):
    """Blend each player's selected VQ-decoded map into its texture in place:
    ``(1 - decay) * decoded + decay * previous`` (decay 0: a plain copy, no read), in the
    textures' dtype.

    ``textures`` (P, H, 2W) is the (P, H, W, 2) buffer with rows flattened; ``decoded``
    (C, b, 2b) the dequantised codebook (``value / 127.5 - 1``) of that dtype, so a block's
    row is one run of 2b values (b = 4: eight, unrolled). Returns -1, or the first player
    whose index is outside the database (then nothing is written).
    """
    p_total, h, w2 = textures.shape
    m_total, nby, nbx = vq_indices.shape
    bh, run = decoded.shape[1], decoded.shape[2]
    for p in range(p_total):
        if index[p] < 0 or index[p] >= m_total:
            return p
    keep = textures.dtype.type(1.0 - decay)
    dec = textures.dtype.type(decay)
    blend = decay != 0.0
    full = min(nbx, w2 // run) if run == RUN else 0  # blocks whose row run_blend takes
    covered = min(w2, nbx * run)
    flat = decoded.reshape(-1)
    for p in prange(p_total):
        k = index[p]
        # Full rows of RUN values: one vector blend each (run_blend; a 64 x 64 map 2.4 ->
        # ~0.8 us in-kernel on the dev VM). Other widths and a texture's partial last block:
        # the row's blocks go to ``line`` first and are blended in one pass over the row
        # (a loop LLVM vectorises), the same bits.
        line = np.empty(w2, textures.dtype)
        for by in range(nby):
            for yy in range(min(bh, h - by * bh)):
                row = textures[p, by * bh + yy]
                codes = vq_indices[k, by]
                for bx in range(full):
                    run_blend(flat, (codes[bx] * bh + yy) * RUN, row, RUN * bx, keep, dec, blend)
                out = line if blend else row
                for bx in range(full, nbx):
                    src = decoded[codes[bx], yy]
                    x0 = run * bx
                    for j in range(min(run, w2 - x0)):
                        out[x0 + j] = src[j]
                if blend:
                    for x in range(full * run, covered):
                        row[x] = keep * line[x] + dec * row[x]
    return -1


# ----------------------------------------------------------------------------- dynamics
@njit(cache=True, parallel=True, fastmath=_CONTRACT, error_model="numpy")
def dynamics(rot, weights, state, fps, rscale, vstd, fmean, fstd, fmin, fmax, vlim, rlim, teleport, skip_t, skip_b,
             wts, biases, act, scratch, features):
    """The dynamics stage (kernels/numpy_dynamics.py) of players rot (P, 4, 4): adds the
    residual to weights (P, K) and advances state (P, 2K + 25), one player a task.

    Features, velocities and the restart test in float64 (``features`` (P, 12) float64: a
    player's pose features, a row each so that no task allocates); the network (``skip_t``
    (D, K) and ``wts`` (in, out), transposed) in weights' dtype; ``scratch`` (P, 3, 1,
    widest layer) of that dtype: a player's input, and two activation rows."""
    p_total, k = weights.shape
    nf = 12
    layers = len(wts)
    for p in prange(p_total):
        st = state[p]
        f = features[p]
        for j in range(4):
            w, x, y, z = _unit(rot[p], j)
            rx, ry, rz = _quat_log(w, x, y, z)
            f[3 * j], f[3 * j + 1], f[3 * j + 2] = rx, ry, rz
        cold = st[2 * k + 2 * nf] == 0.0
        for c in range(nf):
            f1 = float(st[2 * k + c])
            if not (abs(f[c] - f1) <= teleport):  # a jump (or a NaN)
                cold = True
        for c in range(2 * k + 2 * nf + 1):  # a state that is not all finite restarts: a NaN never persists
            if not math.isfinite(st[c]):
                cold = True
        xin = scratch[p, 0]
        for c in range(k):
            xin[0, c] = 0.0 if cold else st[c] / rscale
            xin[0, k + c] = 0.0 if cold else st[k + c] / rscale
        for c in range(nf):
            f1 = f[c] if cold else float(st[2 * k + c])
            f2 = f[c] if cold else float(st[2 * k + nf + c])
            v0 = min(max((f[c] - f1) * fps, -vlim[c]), vlim[c])
            v1 = min(max((f1 - f2) * fps, -vlim[c]), vlim[c])
            xin[0, 2 * k + c] = v0 / vstd[c]
            xin[0, 2 * k + nf + c] = v1 / vstd[c]
            xin[0, 2 * k + 2 * nf + c] = (min(max(f[c], fmin[c]), fmax[c]) - fmean[c]) / fstd[c]
        src, dst = xin, scratch[p, 1]
        for i in range(layers):
            _layer(src, dst, wts[i], biases[i], 1)
            if i < layers - 1:
                _activate(dst, 1, wts[i].shape[1], act)
            src, dst = dst, (scratch[p, 2] if i == 0 else src)
        out = scratch[p, 2] if layers % 2 == 0 else scratch[p, 1]  # the last layer's output row
        skip = scratch[p, 1] if layers % 2 == 0 else scratch[p, 2]
        _layer(xin, skip, skip_t, skip_b, 1)
        for c in range(k):
            r = min(max(rscale * (out[0, c] + skip[0, c]), -rlim[c]), rlim[c])
            r1 = 0.0 if cold else st[c]
            weights[p, c] = weights[p, c] + r
            st[k + c] = r1
            st[c] = r
        for c in range(nf):
            f1 = f[c] if cold else float(st[2 * k + c])
            st[2 * k + nf + c] = f1
            st[2 * k + c] = f[c]
        st[2 * k + 2 * nf] = 1.0


# ----------------------------------------------------------------------------- serial twins
def _serial_twin(kernel):
    """``kernel``'s Python body compiled without ``parallel``, under its own name.

    The twin gets its own qualified name because numba's on-disk cache keys a function by
    its name and bytecode, not by its compile options: two dispatchers of one function
    would overwrite each other's cache entries."""
    fn = kernel.py_func
    name = fn.__name__ + "_serial"
    code = fn.__code__.replace(co_name=name, co_qualname=fn.__qualname__ + "_serial")
    twin = pytypes.FunctionType(code, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    twin.__qualname__, twin.__module__, twin.__doc__ = fn.__qualname__ + "_serial", fn.__module__, fn.__doc__
    options = {k: v for k, v in kernel.targetoptions.items() if k not in ("parallel", "nopython")}
    return njit(cache=True, **options)(twin)


inference_serial = _serial_twin(inference)
pca_decode_serial = _serial_twin(pca_decode)
skin_normals_serial = _serial_twin(skin_normals)
select_serial = _serial_twin(select)
unpack_serial = _serial_twin(unpack)
dynamics_serial = _serial_twin(dynamics)


#: frame_serial's inputs, in stage order (each kernel's arguments, less the leading array it
#: shares with the kernel before it)
FRAME_FIELDS = ("rot", "weights", "drama", "fmin", "fmax", "fmean", "fstd", "wts", "biases", "act", "scale", "scratch",
                "z", "mean", "basis", "offsets_flat", "tile", "player_chunks", "offsets", "rest_t", "skin_t", "heights",
                "faces_t", "weld_t", "weld", "positions", "normals", "xyz", "posed", "unit", "R", "t",
                "keys", "index", "decoded", "vq_indices", "decay", "textures")


@structref.register
class FrameArgsType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(t)) for name, t in fields)


class FrameArgs(structref.StructRefProxy):
    """frame_serial's inputs as one object (a numba structref): the runtime builds it once,
    and a call unboxes one pointer instead of ~30 arrays (numba's dispatch of frame_serial
    2.5 -> 0.6 us a call on the dev VM, at one player a tenth of the frame). Built by
    :func:`frame_args` (cached), not by this class, whose constructor compiles anew in
    every process."""


structref.define_constructor(FrameArgs, FrameArgsType, FRAME_FIELDS)
structref.define_boxing(FrameArgsType, FrameArgs)


@njit(cache=True)
def frame_args(*args):
    """A :class:`FrameArgs` of :data:`FRAME_FIELDS`, in that order."""
    return FrameArgs(*args)


@njit(cache=True, error_model="numpy")
def frame_serial(a):
    """A whole frame of a small batch (every player every stage) in one compiled call: the
    five serial twins in stage order, as the stages call them, on :class:`FrameArgs` a. At
    one player most of a stage-by-stage frame is not arithmetic: each of the five calls
    pays numba's dispatch (~0.9 us a call and ~0.1 us an array argument on the dev VM) and
    the runtime's Python around it. Same kernels, so the same bits. Returns unpack's code
    (-1, or a bad player)."""
    inference_serial(a.rot, a.weights, a.drama, a.fmin, a.fmax, a.fmean, a.fstd, a.wts, a.biases, a.act, a.scale,
                     a.scratch, a.z)
    pca_decode_serial(a.weights, a.mean, a.basis, a.offsets_flat, a.tile, a.player_chunks)
    skin_normals_serial(a.rot, a.offsets, a.rest_t, a.skin_t, a.heights, a.faces_t, a.weld_t, a.weld, a.positions,
                        a.normals, a.xyz, a.posed, a.unit, a.R, a.t)
    select_serial(a.weights, a.keys, a.index)
    return unpack_serial(a.index, a.decoded, a.vq_indices, a.decay, a.textures)


#: stage_serial's stage numbers
FRAME_STAGES = ("inference", "deform", "select", "unpack")


@njit(cache=True, error_model="numpy")
def stage_serial(a, stage):
    """One stage of :func:`frame_serial` (``FRAME_STAGES[stage]``) on :class:`FrameArgs` a,
    for the stage-by-stage calls of such a batch: the same twins, one argument to dispatch
    instead of up to 15 (numba's dispatch of inference's 13 arguments, two of them tuples
    of arrays, took 1.1 us on the dev VM; see NumbaRuntime.STRUCT_STAGES for where it
    pays). Returns unpack's code (-1, or a bad player); -1 for the other stages."""
    if stage == 0:
        inference_serial(a.rot, a.weights, a.drama, a.fmin, a.fmax, a.fmean, a.fstd, a.wts, a.biases, a.act,
                         a.scale, a.scratch, a.z)
    elif stage == 1:
        pca_decode_serial(a.weights, a.mean, a.basis, a.offsets_flat, a.tile, a.player_chunks)
        skin_normals_serial(a.rot, a.offsets, a.rest_t, a.skin_t, a.heights, a.faces_t, a.weld_t, a.weld,
                            a.positions, a.normals, a.xyz, a.posed, a.unit, a.R, a.t)
    elif stage == 2:
        select_serial(a.weights, a.keys, a.index)
    elif stage == 3:
        return unpack_serial(a.index, a.decoded, a.vq_indices, a.decay, a.textures)
    return -1


#: kernel name -> (parallel kernel, serial twin)
SERIAL = {"inference": (inference, inference_serial), "pca_decode": (pca_decode, pca_decode_serial),
          "skin_normals": (skin_normals, skin_normals_serial), "select": (select, select_serial),
          "unpack": (unpack, unpack_serial), "dynamics": (dynamics, dynamics_serial)}


def thread_count() -> int:
    """Threads the parallel kernels use now (numba.get_num_threads())."""
    return get_num_threads()


def max_threads() -> int:
    """The most threads numba can use in this process (NUMBA_NUM_THREADS)."""
    return config.NUMBA_NUM_THREADS
