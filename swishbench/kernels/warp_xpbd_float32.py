"""The XPBD substep of :mod:`swishbench.kernels.warp_xpbd` in float32.

One source serves both precisions: this module takes ``warp_xpbd``'s source, replaces its
scalar, vector and matrix types by their float32 kinds, writes the result to the user's
cache (Warp compiles a kernel from its module's source file, so the module must exist as
a file) and imports it from there. The operations and their order stay those of the
float64 kernels; only the rounding differs. Importing this module imports warp.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
import threading
from pathlib import Path

from swishbench.kernels import warp_xpbd as _float64

# Every float64 kind warp_xpbd names (tests/test_warp_backend.py checks that none is left).
SUBSTITUTIONS = (("wp.float64", "wp.float32"), ("wp.vec3d", "wp.vec3"), ("wp.vec4d", "wp.vec4"),
                 ("wp.mat33d", "wp.mat33"), ("(float64)", "(float32)"), ("float64 arrays", "float32 arrays"))


def source() -> str:
    """The float32 module's source."""
    text = Path(_float64.__file__).read_text(encoding="utf-8")
    for old, new in SUBSTITUTIONS:
        text = text.replace(old, new)
    return text


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "swishbench" / "kernels"


_LOCK = threading.Lock()  # one thread of a process writes and imports the module


def load():
    """The float32 kernels' module (written to the cache once per source, then imported)."""
    text = source()
    name = f"swishbench_warp_xpbd_float32_{hashlib.sha256(text.encode()).hexdigest()[:12]}"
    with _LOCK:
        if name in sys.modules:
            return sys.modules[name]
        path = _cache_dir() / f"{name}.py"
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            # A temporary file of its own (several processes or hosts may share the cache),
            # moved into place atomically: a reader sees a whole file, this one or another's
            # of the same text (the name is the text's hash).
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{name}.", suffix=".tmp")
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, path)
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[name] = module
        return module
