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


def load():
    """The float32 kernels' module (written to the cache once per source, then imported)."""
    text = source()
    name = f"swishbench_warp_xpbd_float32_{hashlib.sha256(text.encode()).hexdigest()[:12]}"
    if name in sys.modules:
        return sys.modules[name]
    path = _cache_dir() / f"{name}.py"
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)  # atomic: a concurrent process reads the old file or this one
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
