"""Backend discovery: built-in backends by module path, plugins by entry point.

Nothing is imported until a backend is asked for; a backend whose framework is missing
or broken is reported as unavailable with the reason, never as a crash.
"""

from __future__ import annotations

import importlib
import warnings
from dataclasses import dataclass
from importlib.metadata import entry_points

from swishbench.errors import SwishbenchError

ENTRY_POINT_GROUP = "swishbench.backends"
BUILTIN = {
    "numpy": "swishbench.backends.numpy_backend:NumpyBackend",
    "numba": "swishbench.backends.numba_backend:NumbaBackend",
    "torch": "swishbench.backends.torch_backend:TorchBackend",
    "warp": "swishbench.backends.warp_backend:WarpBackend",
}


@dataclass(frozen=True)
class BackendInfo:
    name: str
    target: str
    available: bool
    version: str
    reason: str
    devices: tuple[str, ...] = ()
    dtypes: tuple[str, ...] = ()
    stages: tuple[str, ...] = ()
    notes: str = ""


def _targets() -> dict[str, str]:
    targets = dict(BUILTIN)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in BUILTIN:  # a built-in keeps its name; say so rather than drop the plugin unseen
            if ep.value != BUILTIN[ep.name]:
                warnings.warn(f"backend plugin '{ep.name}' ({ep.value}, package {_dist_name(ep)}) is ignored: "
                              f"'{ep.name}' is a built-in backend; register the plugin under another name",
                              PluginNameWarning, stacklevel=2)
            continue
        targets.setdefault(ep.name, ep.value)
    return targets


class PluginNameWarning(UserWarning):
    """A backend plugin registered under a built-in backend's name (it is ignored)."""


def _dist_name(ep) -> str:
    dist = getattr(ep, "dist", None)
    return getattr(dist, "name", None) or "unknown"


def _load(target: str):
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def probe(name: str) -> BackendInfo:
    targets = _targets()
    if name not in targets:
        raise SwishbenchError(f"unknown backend '{name}'; known backends: {', '.join(sorted(targets))}")
    try:
        cls = _load(targets[name])
        version = cls.framework_version()
        devices = tuple(cls().devices())
    except Exception as e:  # a broken framework may raise anything on import
        return BackendInfo(name, targets[name], False, "", f"{type(e).__name__}: {e}")
    return BackendInfo(name, targets[name], True, version, "", devices, tuple(cls.dtypes), tuple(cls.stages),
                       getattr(cls, "notes", ""))


def backend_stages(name: str, targets: dict[str, str] | None = None) -> tuple[str, ...]:
    """The stages backend ``name``'s class declares (its module is imported, its framework
    is not); () for a backend whose class cannot be loaded. ``targets``: the registry
    already read (:func:`_targets` scans the entry points)."""
    targets = targets if targets is not None else _targets()
    if name not in targets:
        raise SwishbenchError(f"unknown backend '{name}'; known backends: {', '.join(sorted(targets))}")
    try:
        return tuple(_load(targets[name]).stages)
    except Exception:  # a broken plugin module: no stages to offer
        return ()


def solver_backend_names(targets: dict[str, str] | None = None) -> list[str]:
    """Every registered backend whose stages include ``cloth_step``."""
    targets = targets if targets is not None else _targets()
    return [n for n in sorted(targets) if "cloth_step" in backend_stages(n, targets)]


def check_solver_backend(name: str, what: str) -> str:
    """``name`` if it is a registered backend with a ``cloth_step`` stage; otherwise a
    SwishbenchError that starts with ``what`` (the key or flag) and names the valid ones."""
    targets = _targets()
    solvers = solver_backend_names(targets)
    if name not in solvers:
        known = name in targets
        why = "has no cloth_step stage" if known else "is not a registered backend"
        raise SwishbenchError(f"{what}: '{name}' {why}; backends with a cloth solver: {', '.join(solvers)}")
    return name


def list_backends() -> list[BackendInfo]:
    return [probe(n) for n in _targets()]


def available_backends() -> list[str]:
    return [b.name for b in list_backends() if b.available]


def get_backend(name: str):
    """An instance of backend ``name``; a clear error if it is unknown or unavailable."""
    info = probe(name)
    if not info.available:
        raise SwishbenchError(f"backend '{name}' is unavailable: {info.reason}")
    return _load(info.target)()
