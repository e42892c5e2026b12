"""Explicit SIMD for numba: LLVM vector IR over ``LANES`` players at once.

numba's loop vectoriser does not vectorise the deform's "one lane per player" loops: a
loop of a constant 16 trips is fully unrolled before the vectoriser sees it (and numba
turns LLVM's SLP vectoriser off), and with a run-time trip count the alias checks between
its ~18 row pointers take it back to scalar code. These intrinsics emit the vectors
directly: ``<LANES x float>`` loads, arithmetic and stores, with the same ``contract``
flag as the scalar kernels (``fastmath={"contract"}``), so every lane performs the scalar
code's operations and rounds the same: the bits of a player do not depend on the path
(tests/test_numba_runtime.py).

Layout: a "lanes" array is (rows..., LANES), C-contiguous, lane = player of a block; the
intrinsics do no bounds checks (the runtime sizes every array and the model's face and
weld indices are validated when it is loaded).
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic

#: players a block computes together: 16 float32 are one AVX-512 register, two AVX2 ones
LANES = 16
_FLAGS = ("contract",)


def _is_c_float(a, ndim=3) -> bool:
    """A C-contiguous float array of ndim dimensions (what the intrinsics index flat)."""
    return isinstance(a, types.Array) and a.ndim == ndim and a.layout == "C" and isinstance(a.dtype, types.Float)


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

    def lanes_offset(self, rows, c, i):
        """Flat offset of row i of component c in a (3, rows, LANES) array."""
        b = self.builder
        return b.mul(b.add(b.mul(self.const(c), rows), i), self.const(LANES))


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
def face_normal_add(typingctx, posed, sums, i0, i1, i2, g0, g1, g2):
    """Face (i0, i1, i2)'s edge cross product ``(p1 - p0) x (p2 - p0)`` added to the sums of
    ids g0, g1 then g2 (in that order: equal ids add twice, as the scalar code), for every
    lane: ``posed`` (3, N, LANES) positions, ``sums`` (3, ids, LANES)."""
    if not (_is_c_float(posed) and _is_c_float(sums) and posed.dtype == sums.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        pa, sa = a.array(0), a.array(1)
        vty = a.vector_type(0)
        rows_p, rows_s = builder.extract_value(pa.shape, 1), builder.extract_value(sa.shape, 1)
        corner, ids = [a.index(k) for k in (2, 3, 4)], [a.index(k) for k in (5, 6, 7)]
        x = [[a.load(pa, a.lanes_offset(rows_p, c, i), vty) for c in range(3)] for i in corner]

        def sub(u, v):
            return builder.fsub(u, v, flags=_FLAGS)

        def mul(u, v):
            return builder.fmul(u, v, flags=_FLAGS)

        ax, ay, az = (sub(x[1][c], x[0][c]) for c in range(3))
        bx, by, bz = (sub(x[2][c], x[0][c]) for c in range(3))
        normal = (sub(mul(ay, bz), mul(az, by)), sub(mul(az, bx), mul(ax, bz)), sub(mul(ax, by), mul(ay, bx)))
        for g in ids:
            for c in range(3):
                off = a.lanes_offset(rows_s, c, g)
                a.store(builder.fadd(a.load(sa, off, vty), normal[c], flags=_FLAGS), sa, off)
        return context.get_dummy_value()

    return types.none(posed, sums, i0, i1, i2, g0, g1, g2), codegen


@intrinsic
def rows_to_lanes(typingctx, rows, lanes, c, v0):
    """``lanes[c, v0:v0 + LANES, :] = rows[:, c, v0:v0 + LANES].T``: rows (LANES, 3, N), one
    player's component rows a lane; lanes (3, N, LANES). One LANES x LANES transpose."""
    if not (_is_c_float(rows) and _is_c_float(lanes) and rows.dtype == lanes.dtype):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        ra, la = a.array(0), a.array(1)
        vty = a.vector_type(0)
        c, v0 = a.index(2), a.index(3)
        n_rows, n_lanes = builder.extract_value(ra.shape, 2), builder.extract_value(la.shape, 1)
        src = [a.load(ra, builder.add(builder.mul(builder.add(a.const(3 * lane), c), n_rows), v0), vty)
               for lane in range(LANES)]
        for j, col in enumerate(_transpose(builder, src)):
            row = builder.add(builder.mul(c, n_lanes), builder.add(v0, a.const(j)))
            a.store(col, la, builder.mul(row, a.const(LANES)))
        return context.get_dummy_value()

    return types.none(rows, lanes, c, v0), codegen


@intrinsic
def lanes_to_vertices(typingctx, lanes, ids, by_id, v0, out, p0, n_players):
    """``out[p0 + l, v0 + j, :] = lanes[:, r_j, l]`` for lanes l < n_players and j < LANES,
    where r_j = ids[v0 + j] if by_id else v0 + j: lanes (3, rows, LANES), out (P, N, 3).

    Three LANES x LANES transposes, then each player's 3 * LANES values interleaved into
    one contiguous store (its vertices v0..v0 + LANES - 1, xyz each)."""
    if not (_is_c_float(lanes) and _is_c_float(out) and lanes.dtype == out.dtype and isinstance(ids, types.Array)):
        return None

    def codegen(context, builder, sig, args):
        a = _Arrays(context, builder, sig, args)
        la, ia, oa = a.array(0), a.array(1), a.array(4)
        vty = a.vector_type(0)
        by_id = context.cast(builder, args[2], sig.args[2], types.boolean)
        v0, p0, n_players = a.index(3), a.index(5), a.index(6)
        n_rows, n_out = builder.extract_value(la.shape, 1), builder.extract_value(oa.shape, 1)
        rows = []
        for j in range(LANES):
            v = builder.add(v0, a.const(j))
            g = builder.load(builder.gep(ia.data, [v], inbounds=True))
            rows.append(builder.select(by_id, context.cast(builder, g, sig.args[1].dtype, types.intp), v))
        comps = [_transpose(builder, [a.load(la, a.lanes_offset(n_rows, c, r), vty) for r in rows])
                 for c in range(3)]  # comps[c][l]: vertex j -> lanes[c, r_j, l]
        first_two = _mask(range(2 * LANES))
        third = _mask(list(range(LANES)) * 2)
        xyz = _mask((e % 3) * LANES + e // 3 for e in range(3 * LANES))  # element e: component e % 3
        for lane in range(LANES):
            with builder.if_then(builder.icmp_signed("<", a.const(lane), n_players)):
                xy = builder.shuffle_vector(comps[0][lane], comps[1][lane], first_two)
                zz = builder.shuffle_vector(comps[2][lane], comps[2][lane], third)
                start = builder.mul(builder.add(builder.mul(builder.add(p0, a.const(lane)), n_out), v0), a.const(3))
                a.store(builder.shuffle_vector(xy, zz, xyz), oa, start)
        return context.get_dummy_value()

    return types.none(lanes, ids, by_id, v0, out, p0, n_players), codegen
