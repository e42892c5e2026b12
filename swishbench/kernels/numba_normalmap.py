"""The tail of the bake's tangent normals in numba (CPU, serial, ``nogil``, cached): one pass
over the texels instead of numpy's fifteen, and without the GIL.

``normalmap.tangent_normals`` turns the height map's spectral gradient into tangent-space
XY normals: scale by the surface's metres per unit UV, normalise overflow-safe, clip. In
numpy each step is a pass over the whole map (a float64 array of 1 MB a production map) and
the passes took as long as the transforms; behind a GPU bake's solver they run on the target
pool, where numpy's many operations also contend for the GIL.

Numerics: the same IEEE operations in the same order as the numpy path (no fast-math, so no
fused multiply-adds): its result bit for bit (tests/test_normalmap.py).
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
