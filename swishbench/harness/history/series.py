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
    order: int = 0  # the record's position in the store's order (commit time, then record)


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
    for n, r in enumerate(ok):
        for f in figures[r.id]:
            if (column and column not in f.column) or (step and step not in f.step):
                continue
            s = Series(r.kind, r.machine_key, r.scene or "?", r.scene_hash, f.column, f.step, f.metric, f.unit)
            s = out.setdefault(s.key, s)
            s.points.append(Point(r.id, r.git_commit, r.dirty, r.commit_time or r.created, f.value, f.lo, f.hi,
                                  f.players, n))
    return list(out.values()), failed


def per_commit_median(series: Series) -> list[tuple[str, float]]:
    commits, values = series.by_commit()
    return [(c, float(np.median(v))) for c, v in zip(commits, values)]


COMMON_MIN_SERIES = 3  # a run needs this many time series for its common factor to mean anything
COMMON_COLUMN, COMMON_STEP = "every column", "common factor"
COMPOSITE_STEPS = ("frame",)  # steps that contain the others: divided by the factor, never part of it


def common_factor(series: list[Series]) -> tuple[list[Series], list[Series]]:
    """(each series relative to its run's common factor, the factors as series of their own).

    A machine's slow episode, or a move to a busier host, makes every stage of a run slower
    by about one factor; one kernel's change moves its own stage (and the frame that contains
    it). So each record gets a factor: the median, over the run's time series (one machine,
    scene, metric; at least ``COMMON_MIN_SERIES``, the frame left out: it contains the
    others), of its figure's ratio to that series' own median. Divided by it, the episode
    cancels and a kernel's step stays, a little smaller: one stage of several moves the
    median by a part of the spread between the others (benchmarks/history_steps.py measures
    it). A change that moves half the stages or more lands in the factor instead, which has
    a series of its own (its steps: what every stage shared, the machine, the harness, the
    build). A record with too few series for a factor is left out of the relative series;
    series of other units, and runs with too few series, come back unchanged, without a factor."""
    groups: dict[tuple, list[Series]] = {}
    for s in series:
        if s.unit == "us":
            groups.setdefault((s.kind, s.machine, s.scene, s.scene_hash, s.metric), []).append(s)
    scaled: dict[int, Series] = {}
    factors = []
    for (kind, machine, scene, scene_hash, metric), group in groups.items():
        parts = [s for s in group if s.step not in COMPOSITE_STEPS]
        if len(parts) < COMMON_MIN_SERIES:
            continue
        deviations: dict[int, list[float]] = {}
        for s in parts:
            logs = {p.record_id: np.log(p.value) for p in s.points if np.isfinite(p.value) and p.value > 0}
            if not logs:
                continue
            centre = float(np.median(list(logs.values())))
            for rid, v in logs.items():
                deviations.setdefault(rid, []).append(v - centre)
        factor = {rid: float(np.exp(np.median(d))) for rid, d in deviations.items() if len(d) >= COMMON_MIN_SERIES}
        for s in group:
            rel = Series(s.kind, s.machine, s.scene, s.scene_hash, s.column, s.step, s.metric, s.unit)
            for p in s.points:
                f = factor.get(p.record_id)
                if f is None:  # too few of the run's series in this record to tell the machine's share
                    continue
                rel.points.append(Point(p.record_id, p.commit, p.dirty, p.when, p.value / f,
                                        None if p.lo is None else p.lo / f, None if p.hi is None else p.hi / f,
                                        p.players, p.order))
            scaled[id(s)] = rel
        first = {}
        for s in group:
            for p in s.points:
                first.setdefault(p.record_id, p)
        common = Series(kind, machine, scene, scene_hash, COMMON_COLUMN, COMMON_STEP, metric, "ratio")
        common.points = [Point(rid, first[rid].commit, first[rid].dirty, first[rid].when, f, None, None, None,
                               first[rid].order)
                         for rid, f in sorted(factor.items(), key=lambda kv: first[kv[0]].order)]
        factors.append(common)
    return [scaled.get(id(s), s) for s in series], factors
