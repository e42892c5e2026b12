"""The step search of a store's series, as `history show` reads it, cached in the store.

Each series is searched relative to its run's common factor (:func:`~.series.common_factor`),
the factors as series of their own; ``absolute`` searches the figures themselves. A search's
result is kept in the store (table ``derived``) under the series' key and a digest of what it
read (its commits and values, and the search's settings), so `history show` in a fresh
process imports the change-point library only for a series that changed since; recording
into a store (``swishbench record``, ``--record``) searches what changed right away.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict

from swishbench.harness.history import steps
from swishbench.harness.history.series import Series, common_factor, load_series
from swishbench.harness.history.store import Store

CACHE_VERSION = 1  # raise when the search changes in a way its settings below do not say


def _ruptures_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ruptures")  # read from its metadata: the package itself is not imported
    except PackageNotFoundError:
        return "?"


def _digest(commits: list[str], values: list[list[float]]) -> str:
    what = [CACHE_VERSION, _ruptures_version(), steps.PENALTY, steps.MIN_STEP, steps.LEVEL, steps.NOISE_FLOOR,
            commits, [[float(x) for x in v] for v in values]]
    return hashlib.sha256(json.dumps(what).encode()).hexdigest()


def detect_cached(store: Store, key: str, commits: list[str], values: list[list[float]]) -> list[steps.Step]:
    """:func:`~.steps.detect`, its result kept in ``store`` under ``key``."""
    digest = _digest(commits, values)
    hit = store.cached(key, digest)
    if hit is not None:
        return [steps.Step(**d) for d in json.loads(hit)]
    found = steps.detect(commits, values)
    store.cache(key, digest, json.dumps([asdict(f) for f in found]))
    return found


def search(store: Store, series: list[Series], absolute: bool = False) -> list[tuple[Series, Series, list]]:
    """(series as stored, the series searched, its steps) for each series, then each run's
    common factor (absent with ``absolute``)."""
    relative, factors = (series, []) if absolute else common_factor(series)
    mode = "absolute" if absolute else "relative"
    out = []
    for s, searched in [*zip(series, relative), *zip(factors, factors)]:
        key = json.dumps([mode, *searched.key])
        out.append((s, searched, detect_cached(store, key, *searched.by_commit())))
    return out


def warm(store: Store, scene: str | None = None) -> int:
    """Search every time series of ``store`` (of ``scene``) as `history show` will; the
    number of series searched."""
    every, _ = load_series(store, scene=scene, metric="median_us")
    return len(search(store, every))
