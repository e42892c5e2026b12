"""Runtime arrays at a fixed place in their page (backends.aligned), the same in every process."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from swishbench.backends.aligned import PAGE, STAGGER, Arena


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64, np.uint32])
def test_arena_arrays_are_zeroed_contiguous_and_placed_by_their_order(dtype):
    arena, rng = Arena(), np.random.default_rng(0)
    shapes = [(3,), (5, 7), (2, 3, 4), (1000,)]
    arrays = [arena.zeros(s, dtype) for s in shapes]
    for i, (a, shape) in enumerate(zip(arrays, shapes)):
        assert a.shape == shape and a.dtype == dtype and a.flags.c_contiguous and not a.any()
        assert a.ctypes.data % PAGE == (i * STAGGER) % PAGE
    src = rng.normal(size=(6, 5)).T  # not contiguous: the copy is
    got = arena.copy(src, dtype)
    assert got.flags.c_contiguous and np.array_equal(got, src.astype(dtype))
    assert got.ctypes.data % PAGE == (len(shapes) * STAGGER) % PAGE
    arrays[1][...] = 1  # arrays do not overlap
    assert not arrays[0].any() and not arrays[2].any()


CHILD = """
import numpy as np
from swishbench.backends import get_backend
from swishbench.testing.models import random_model
rt = get_backend("numba").runtime(random_model(seed=1), "cpu", "float32", 5)
print(sorted((k, v.ctypes.data % 4096) for k, v in rt.buffers.items()), rt._wts[0].ctypes.data % 4096)
"""


def test_a_numba_runtime_lays_its_arrays_out_alike_in_two_processes():
    pytest.importorskip("numba")
    runs = [subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True).stdout
            for _ in range(2)]
    assert runs[0] == runs[1] and runs[0].strip()
