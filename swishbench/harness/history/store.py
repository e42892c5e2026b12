"""The results store: every run, sweep, stress, gate or pytest-benchmark result, appended.

SQLite through the standard library: one file, nothing to install or run, and the tools a
user already has read it (``sqlite3 STORE 'select ...'``, pandas' ``read_sql``, DuckDB's
``ATTACH``). A record is never overwritten: re-adding the same content is a no-op (its
sha256 is the key), anything else is a new row. Each record is keyed by what makes two
results comparable: the commit and its dirty flag, the machine's identity and the scene's
hash; a record whose machine did not record ``cpu_id`` is stored as unidentified and is
never put in one series with an identified one. Figures are long-form rows (a record's
column, step, metric, value and interval), which is what a plot over commits or a
change-point search reads.

Tables (schema version in ``meta``):

``records``: id, kind (run, sweep, stress, gate, pytest-benchmark), schema, source,
content_sha256, created, imported, git_commit, dirty, commit_time, machine_key,
identified, machine (JSON), scene, scene_hash, artifacts (JSON), status (ok / failed),
reason.

``figures``: record_id, column_name, step, metric, unit, value, lo, hi, players, n.

``derived`` (made on first use, a cache: dropping it loses nothing): key, digest, value; the
step searches of :mod:`~.search`.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from swishbench.errors import SwishbenchError

SCHEMA_VERSION = 1

_TABLES = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS records (
  id INTEGER PRIMARY KEY,
  kind TEXT NOT NULL,
  schema TEXT,
  source TEXT,
  content_sha256 TEXT NOT NULL UNIQUE,
  created TEXT,
  imported TEXT NOT NULL,
  git_commit TEXT,
  dirty INTEGER,
  commit_time TEXT,
  machine_key TEXT NOT NULL,
  identified INTEGER NOT NULL,
  machine TEXT,
  scene TEXT,
  scene_hash TEXT,
  artifacts TEXT,
  status TEXT NOT NULL DEFAULT 'ok',
  reason TEXT
);
CREATE TABLE IF NOT EXISTS figures (
  record_id INTEGER NOT NULL REFERENCES records(id) ON DELETE CASCADE,
  column_name TEXT NOT NULL,
  step TEXT NOT NULL,
  metric TEXT NOT NULL,
  unit TEXT NOT NULL,
  value REAL NOT NULL,
  lo REAL,
  hi REAL,
  players INTEGER,
  n INTEGER
);
CREATE INDEX IF NOT EXISTS figures_by_record ON figures(record_id);
CREATE INDEX IF NOT EXISTS records_by_series ON records(scene, machine_key);
CREATE INDEX IF NOT EXISTS records_by_commit ON records(git_commit);
"""


@dataclass
class Figure:
    """One figure of a record: ``value`` [unit] with its interval (``lo``, ``hi``) where known."""

    column: str
    step: str
    metric: str  # e.g. "median_us", "vertex_rmse_mm", "ratio_p25"
    unit: str  # "us", "mm", "deg", "ratio", ...
    value: float
    lo: float | None = None
    hi: float | None = None
    players: int | None = None
    n: int | None = None  # the samples behind it


@dataclass
class Record:
    """One result, as the store keeps it (see the module docstring for the keys)."""

    kind: str
    content_sha256: str
    machine: dict = field(default_factory=dict)
    figures: list[Figure] = field(default_factory=list)
    schema: str | None = None
    source: str | None = None
    created: str | None = None
    git_commit: str | None = None
    dirty: bool | None = None
    commit_time: str | None = None
    scene: str | None = None
    scene_hash: str | None = None
    artifacts: list | None = None
    status: str = "ok"
    reason: str | None = None
    id: int | None = None

    @property
    def machine_key(self) -> str:
        return machine_key(self.machine)[0]


def machine_key(machine: dict) -> tuple[str, bool]:
    """(key, identified): what makes two records' timings comparable. Identified: the CPU
    identity (vendor, family, model, SIMD width; a "AMD EPYC" name alone covers both a Zen 5
    and an older EPYC), the usable cores, and each GPU's name and driver. Without
    ``cpu_id`` the key says "unidentified" and never equals an identified one."""
    gpus = machine.get("gpu") or []
    gpu = ", ".join(f"{g.get('name')} (driver {g.get('driver', '?')})" for g in gpus if isinstance(g, dict))
    cores = machine.get("usable_cores") or machine.get("logical_cores")
    tail = f" / {cores} cores" + (f" / {gpu}" if gpu else "")
    cpu_id = machine.get("cpu_id") or {}
    if cpu_id.get("family") is not None and cpu_id.get("model") is not None:
        return (f"{machine.get('cpu') or cpu_id.get('vendor')} family {cpu_id['family']} model {cpu_id['model']} "
                f"{cpu_id.get('simd') or ''}".rstrip() + tail, True)
    return f"unidentified: {machine.get('cpu') or 'unknown CPU'}" + tail, False


class Store:
    """An SQLite results store at ``path`` (created where missing)."""

    def __init__(self, path: str | Path, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise SwishbenchError(f"{self.path}: no results store here (record into one with --record {self.path})")
        if self.path.parent and not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, timeout=30)
            self.db.execute("PRAGMA foreign_keys = ON")
            version = self._version()
        except sqlite3.DatabaseError as e:
            raise SwishbenchError(f"{self.path}: not a swishbench results store ({e})") from None
        if version is None:
            with self.db:
                self.db.executescript(_TABLES)
                self.db.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        elif version > SCHEMA_VERSION:
            raise SwishbenchError(f"{self.path}: store schema version {version} is newer than this swishbench "
                                  f"reads ({SCHEMA_VERSION}): upgrade swishbench")

    def _version(self) -> int | None:
        has_meta = self.db.execute("SELECT name FROM sqlite_master WHERE type='table' AND name='meta'").fetchone()
        if not has_meta:
            if self.db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]:
                raise sqlite3.DatabaseError("an SQLite file with other tables")
            return None
        row = self.db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        return int(row[0]) if row else None

    def close(self) -> None:
        self.db.close()

    # A cache of derived results (the step search of a series), keyed by what they were
    # computed from: never data, so it is made on first use and needs no schema version.
    def cached(self, key: str, digest: str) -> str | None:
        try:
            row = self.db.execute("SELECT value FROM derived WHERE key = ? AND digest = ?", (key, digest)).fetchone()
        except sqlite3.OperationalError:  # no cache table yet
            return None
        return row[0] if row else None

    def cache(self, key: str, digest: str, value: str) -> None:
        """Keep ``value`` for ``key`` (best effort: a store the user cannot write is read as is)."""
        try:
            with self.db:
                self.db.execute("CREATE TABLE IF NOT EXISTS derived (key TEXT PRIMARY KEY, digest TEXT NOT NULL, "
                                "value TEXT NOT NULL)")
                self.db.execute("INSERT OR REPLACE INTO derived VALUES (?, ?, ?)", (key, digest, value))
        except sqlite3.OperationalError:  # read-only file or folder
            pass

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, record: Record) -> int | None:
        """Append ``record`` (one transaction: all its figures or none); None where a record
        of the same content is already in the store."""
        key, identified = machine_key(record.machine)
        with self.db:
            cur = self.db.execute(
                "INSERT OR IGNORE INTO records (kind, schema, source, content_sha256, created, imported, git_commit, "
                "dirty, commit_time, machine_key, identified, machine, scene, scene_hash, artifacts, status, reason) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (record.kind, record.schema, record.source, record.content_sha256, record.created,
                 datetime.now(timezone.utc).isoformat(timespec="seconds"), record.git_commit,
                 None if record.dirty is None else int(record.dirty), record.commit_time, key, int(identified),
                 json.dumps(record.machine, sort_keys=True), record.scene, record.scene_hash,
                 json.dumps(record.artifacts) if record.artifacts is not None else None, record.status, record.reason))
            if cur.rowcount == 0:
                return None
            rid = cur.lastrowid
            self.db.executemany(
                "INSERT INTO figures VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [(rid, f.column, f.step, f.metric, f.unit, float(f.value), f.lo, f.hi, f.players, f.n)
                 for f in record.figures])
        return rid

    def records(self, scene: str | None = None, machine: str | None = None, kind: str | None = None,
                status: str | None = None) -> list[Record]:
        """The records (without figures), oldest commit first, filtered where asked; ``machine``
        matches a substring of the machine key."""
        where, args = [], []
        for col, value in (("scene", scene), ("kind", kind), ("status", status)):
            if value is not None:
                where.append(f"{col} = ?")
                args.append(value)
        if machine is not None:
            where.append("instr(machine_key, ?) > 0")
            args.append(machine)
        sql = ("SELECT id, kind, schema, source, content_sha256, created, git_commit, dirty, commit_time, machine, "
               "scene, scene_hash, artifacts, status, reason FROM records"
               + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY coalesce(commit_time, created), created, id")
        out = []
        for row in self.db.execute(sql, args):
            (rid, kind_, schema, source, sha, created, commit, dirty, ctime, mach, scene_, shash, arts, st, why) = row
            out.append(Record(kind=kind_, content_sha256=sha, machine=json.loads(mach or "{}"), schema=schema,
                              source=source, created=created, git_commit=commit,
                              dirty=None if dirty is None else bool(dirty), commit_time=ctime, scene=scene_,
                              scene_hash=shash, artifacts=json.loads(arts) if arts else None, status=st,
                              reason=why, id=rid))
        return out

    def figures(self, record_ids: list[int], metric: str | None = None) -> dict[int, list[Figure]]:
        """The figures of the given records, by record id."""
        out: dict[int, list[Figure]] = {rid: [] for rid in record_ids}
        ids = list(record_ids)
        for start in range(0, len(ids), 500):  # under SQLite's limit of bound variables
            part = ids[start:start + 500]
            sql = ("SELECT record_id, column_name, step, metric, unit, value, lo, hi, players, n FROM figures WHERE "
                   f"record_id IN ({', '.join('?' * len(part))})" + (" AND metric = ?" if metric else ""))
            for row in self.db.execute(sql, part + ([metric] if metric else [])):
                out[row[0]].append(Figure(*row[1:]))
        return out

    def count(self) -> int:
        return self.db.execute("SELECT count(*) FROM records").fetchone()[0]

    def has_commit(self, commit: str, scene: str, machine: str) -> Record | None:
        """The record of ``commit`` on this scene and machine key (a backfill's resume point)."""
        for r in self.records(scene=scene):
            if r.git_commit == commit and r.machine_key == machine:
                return r
        return None
