"""The store's figures as series over commits: one per machine, scene, column, step and metric.

Records of two machines (two machine keys) are never in one series; nor are records of two
scene hashes of one scene name (the scene file changed: a new series begins, named by its
hash). A commit measured several times has several points; its per-commit value (what a
step search and a table read) is their median. Failed records have no figures and are
listed beside the series, with their reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swishbench.harness.history.store import Record, Store


@dataclass
class Point:
    record_id: int
    commit: str | None
    dirty: bool | None
    when: str | None  # the commit's date where known, else the record's
    value: float
    lo: float | None
    hi: float | None
    players: int | None


@dataclass
class Series:
    kind: str  # run, sweep, stress, gate, pytest-benchmark: never one series of two kinds
    machine: str
    scene: str
    scene_hash: str | None
    column: str
    step: str
    metric: str
    unit: str
    points: list[Point] = field(default_factory=list)

    @property
    def key(self) -> tuple:
        return (self.kind, self.machine, self.scene, self.scene_hash, self.column, self.step, self.metric)

    def by_commit(self) -> tuple[list[str], list[list[float]]]:
        """Commits in order (a record without a commit is its own "commit", named by its id)
        and each one's values."""
        order: dict[str, list[float]] = {}
        for p in self.points:
            order.setdefault(p.commit or f"record {p.record_id}", []).append(p.value)
        return list(order), list(order.values())

    def per_player(self) -> bool:
        return self.unit == "us" and all(p.players for p in self.points)


def load_series(store: Store, scene: str | None = None, machine: str | None = None, column: str | None = None,
                step: str | None = None, metric: str | None = None, kinds: tuple[str, ...] | None = None,
                include_dirty: bool = False) -> tuple[list[Series], list[Record]]:
    """(series, failed records) of the store, filtered where asked (``machine``, ``column``,
    ``step``: substrings; ``scene``, ``metric``: exact). Dirty records (uncommitted changes)
    are left out unless asked: their code is no commit's."""
    records = [r for r in store.records(scene=scene, machine=machine)
               if (kinds is None or r.kind in kinds) and (include_dirty or not r.dirty)]
    failed = [r for r in records if r.status != "ok"]
    ok = [r for r in records if r.status == "ok"]
    figures = store.figures([r.id for r in ok], metric)
    out: dict[tuple, Series] = {}
    for r in ok:
        for f in figures[r.id]:
            if (column and column not in f.column) or (step and step not in f.step):
                continue
            s = Series(r.kind, r.machine_key, r.scene or "?", r.scene_hash, f.column, f.step, f.metric, f.unit)
            s = out.setdefault(s.key, s)
            s.points.append(Point(r.id, r.git_commit, r.dirty, r.commit_time or r.created, f.value, f.lo, f.hi,
                                  f.players))
    return list(out.values()), failed


def per_commit_median(series: Series) -> list[tuple[str, float]]:
    commits, values = series.by_commit()
    return [(c, float(np.median(v))) for c, v in zip(commits, values)]
