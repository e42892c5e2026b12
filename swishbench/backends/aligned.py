"""Host arrays at a fixed place in the page: the runtimes' buffers, weights and scratch.

numpy places an array wherever malloc does, which differs from one process to the next;
where two arrays a kernel touches together land in the same L1 sets, or a buffer straddles
one more cache line, a step runs a few per cent slower for that process's life. On the dev
VM the numba inference of the gate scene read 7.8-9.0 us between fresh processes of one
commit (each process steady), an offset the gate can only average out over processes.
Placing every array at the start of a page plus a stagger by its order (a cache line a
step, so arrays used together do not all share their sets) makes the layout the same in
every process of the same code, as an engine's own allocator does.
"""

from __future__ import annotations

import operator

import numpy as np

PAGE = 4096
STAGGER = 64 * 5  # bytes between consecutive arrays' starts within their pages (5 lines: not a power of 2)


class Arena:
    """Allocates arrays at ``page start + (i * STAGGER) % PAGE`` for the i-th array."""

    def __init__(self):
        self.count = 0

    def zeros(self, shape, dtype=np.float64) -> np.ndarray:
        dtype = np.dtype(dtype)
        shape = (operator.index(shape),) if np.ndim(shape) == 0 else tuple(operator.index(d) for d in shape)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        place = (self.count * STAGGER) % PAGE
        self.count += 1
        raw = np.zeros(nbytes + 2 * PAGE, np.uint8)
        start = (-raw.ctypes.data) % PAGE + place
        return raw[start:start + nbytes].view(dtype).reshape(shape)

    def copy(self, a, dtype=None) -> np.ndarray:
        """A C-contiguous copy of ``a`` (in ``dtype``, default its own) placed like ``zeros``."""
        a = np.asarray(a)
        out = self.zeros(a.shape, dtype or a.dtype)
        out[...] = a
        return out
