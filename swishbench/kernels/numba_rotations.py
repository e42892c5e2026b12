"""The host's per-frame check of bone rotations, compiled: the common case of the
reference's :func:`~swishbench.kernels.numpy_runtime.validate_rotations` in one call.

Every runtime validates a frame's rotations on the host before it uploads them; at 93
players the reference's numpy calls take ~15 us of the issuing thread (2-core dev VM),
this ~2 us. Its own module so that a GPU runtime loads this kernel alone, not numba's
whole runtime kernel set.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, error_model="numpy")
def normalise_rotations(q, out, lo2, hi2):
    """The reference's :func:`~swishbench.kernels.numpy_runtime.validate_rotations` for the
    common case, on the calling thread, into ``out`` (the runtime's rotations buffer):
    returns False, and writes nothing, unless every squared norm lies in [lo2, hi2] (a NaN
    never does) and every w is non-zero; the caller then takes the reference's path,
    which names the culprit or handles an exact 180 deg rotation. At one player the
    reference's eight numpy calls cost ~7 us; this is well under one.

    The squared norm pairs the components as numpy's einsum does here, (w^2 + y^2) +
    (x^2 + z^2), and the scale is copysign(1 / sqrt(n2), w) as in the reference, so the
    result is the reference's bit for bit (tests/test_numba_runtime.py checks it, so a numpy
    that sums differently shows)."""
    for p in range(q.shape[0]):
        for j in range(q.shape[1]):
            w, x, y, z = q[p, j, 0], q[p, j, 1], q[p, j, 2], q[p, j, 3]
            n2 = (w * w + y * y) + (x * x + z * z)
            if not (n2 >= lo2 and n2 <= hi2) or w == 0.0:
                return False
    for p in range(q.shape[0]):
        for j in range(q.shape[1]):
            w, x, y, z = q[p, j, 0], q[p, j, 1], q[p, j, 2], q[p, j, 3]
            s = math.copysign(1.0 / math.sqrt((w * w + y * y) + (x * x + z * z)), w)
            out[p, j, 0] = w * s
            out[p, j, 1] = x * s
            out[p, j, 2] = y * s
            out[p, j, 3] = z * s
    return True
