"""The kernels of every backend, one module per framework and concern.

The bake's host steps call numba kernels where numba is installed and keep a numpy path
beside them (the fallback, and the reference the kernels are tested against):
:func:`compiled` gives the kernel module or None, and :func:`numpy_paths` forces the numpy
side for a comparison.
"""

from __future__ import annotations

import contextlib
import importlib
from types import ModuleType

_loaded: dict[str, ModuleType | None] = {}  # kernel module name -> module, or None: numpy's path


def compiled(name: str) -> ModuleType | None:
    """``swishbench.kernels.<name>`` (a numba module), imported on first use; None where numba
    is not installed. Any other import error is raised: a broken kernel must not fall back
    silently."""
    if name not in _loaded:
        try:
            _loaded[name] = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name is None or e.name.split(".")[0] != "numba":
                raise
            _loaded[name] = None
    return _loaded[name]


@contextlib.contextmanager
def numpy_paths(*names: str):
    """Callers of these kernel modules take their numpy path while inside (benchmarks compare
    the two in one process; not thread-safe against callers starting meanwhile)."""
    saved = {n: compiled(n) for n in names}
    _loaded.update(dict.fromkeys(names))
    try:
        yield
    finally:
        _loaded.update(saved)
