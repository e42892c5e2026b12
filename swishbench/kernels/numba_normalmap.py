"""The tail of the bake's tangent normals in numba (CPU, serial, ``nogil``, cached): one pass
over the texels instead of numpy's twenty or so, and without the GIL.

``normalmap.tangent_normals`` turns the height map's spectral gradient into tangent-space
XY normals: scale by the surface's metres per unit UV, normalise overflow-safe, clip. In
numpy each step is a pass over the whole map (a float64 array of 1 MB a production map) and
the passes took as long as the transforms; behind a GPU bake's solver they run on the target
pool, where numpy's many operations also contend for the GIL.

The bake stores the maps as float16, and numpy's float32 -> float16 cast is a scalar loop
(about 4 ns a value on the dev VM: a quarter of a target task); :func:`tangent_tail_half`
writes the float16 bits itself.

Numerics: the same IEEE operations in the same order as the numpy path (no fast-math, so no
fused multiply-adds): its result bit for bit; float16 by way of float32, rounded to nearest
even as numpy's cast rounds (tests/test_normalmap.py).
"""

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def tangent_tail(gx, gy, scale_u, scale_v, out):
    """out[p, 2k:2k + 2] = XY of normalize(-gx / scale_u, -gy / scale_v, 1), clipped to [-1, 1].

    gx, gy: (B, T) float64 d/du and d/dv of B maps of T texels each; scale_u, scale_v: (T,)
    float64; out: (B, 2 T) float32 or float64, all C-contiguous. Flat rows and numpy's error
    model (IEEE results, no zero-division checks) let LLVM vectorise the loop: it was seven
    times slower with either missing, on one Zen 5 core."""
    for p in range(gx.shape[0]):
        x_row, y_row, o = gx[p], gy[p], out[p]
        for k in range(x_row.shape[0]):
            x = -(x_row[k] / scale_u[k])
            y = -(y_row[k] / scale_v[k])
            m = max(max(abs(x), abs(y)), 1.0)  # scale first: no overflow
            x = x / m
            y = y / m
            z = 1.0 / m
            norm = np.sqrt((x * x + y * y) + z * z)
            o[2 * k] = min(max(x / norm, -1.0), 1.0)
            o[2 * k + 1] = min(max(y / norm, -1.0), 1.0)


@njit(cache=True, inline="always")
def _half_bits(f):
    """IEEE float16 bits (uint16) of float32 bits ``f`` (uint32), rounded to nearest even:
    numpy's float32 -> float16 cast (npy_floatbits_to_halfbits), NaN payloads included."""
    sign = np.uint16((f & np.uint32(0x80000000)) >> np.uint32(16))
    exp = f & np.uint32(0x7F800000)
    if exp >= np.uint32(0x47800000):  # overflow, inf or NaN
        sig = f & np.uint32(0x007FFFFF)
        if exp == np.uint32(0x7F800000) and sig != 0:
            nan = np.uint16(0x7C00 + (sig >> np.uint32(13)))
            return sign + (nan + np.uint16(1) if nan == np.uint16(0x7C00) else nan)
        return sign + np.uint16(0x7C00)
    if exp <= np.uint32(0x38000000):  # a subnormal half, or zero
        if exp < np.uint32(0x33000000):
            return sign
        e = exp >> np.uint32(23)
        sig = (np.uint32(0x00800000) + (f & np.uint32(0x007FFFFF))) >> (np.uint32(113) - e)
        if (sig & np.uint32(0x00003FFF)) != np.uint32(0x00001000) or (f & np.uint32(0x000007FF)) != 0:
            sig += np.uint32(0x00001000)
        return sign + np.uint16(sig >> np.uint32(13))
    h_exp = np.uint16((exp - np.uint32(0x38000000)) >> np.uint32(13))
    sig = f & np.uint32(0x007FFFFF)
    if (sig & np.uint32(0x00003FFF)) != np.uint32(0x00001000):
        sig += np.uint32(0x00001000)
    return sign + (np.uint16(sig >> np.uint32(13)) + h_exp)  # a carry into the exponent is right


@njit(cache=True, nogil=True)
def half_bits(values, out):
    """out (uint16, viewed as float16) = float32 ``values`` as numpy casts them, element-wise,
    both flat and C-contiguous."""
    bits = values.view(np.uint32)
    for k in range(bits.shape[0]):
        out[k] = _half_bits(bits[k])


@njit(cache=True, nogil=True, error_model="numpy")
def tangent_tail_half(gx, gy, scale_u, scale_v, out):
    """:func:`tangent_tail` into float16 bits: out (B, 2 T) uint16 (a float16 array's view),
    each value rounded to float32 first, as ``astype(float32).astype(float16)`` rounds."""
    row = np.empty(out.shape[1], dtype=np.float32)
    for p in range(gx.shape[0]):
        tangent_tail(gx[p:p + 1], gy[p:p + 1], scale_u, scale_v, row.reshape(1, -1))
        half_bits(row, out[p])
