"""`swishbench history run`: measure past commits into the store (asv's ``run A..B``).

Each commit is checked out in a git worktree and measured by its own harness, in a process
of its own (``python -m swishbench run SCENE --json``, that tree on ``PYTHONPATH``), pinned
as the gate pins its processes; its JSON goes into the store. A commit that cannot run the
scene (an older harness without a key the scene uses, a crash, a timeout) is recorded as
failed with its reason, so a resumed backfill does not try it again and the dashboard says
why it has no point. Commits already in the store for this scene and machine are skipped:
an interrupted backfill resumes where it stopped. The time budget is checked before each
commit (the median commit's time so far must still fit).

The record's machine is this machine as today's code describes it, beside what the
commit's harness recorded: an older harness did not record ``cpu_id``, and its records
would otherwise be unidentified and never join the series.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from swishbench.errors import SwishbenchError
from swishbench.harness.history import ingest
from swishbench.harness.history.store import Record, Store, machine_key

IDENTITY = ("cpu", "cpu_id", "usable_cores", "gpu")  # what machine_key reads
COMMIT_TIMEOUT_S = 900.0  # one commit's run (a bake and training where its code changed them)


def commits_of(repo: Path, spec: str) -> list[str]:
    """The commits ``spec`` names, oldest first: a range ``A..B``, one revision, or a file of
    hashes (one a line, asv's HASHFILE)."""
    path = Path(spec)
    if path.is_file():
        revs = [line.split()[0] for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
        return [_rev(repo, r) for r in revs]
    if ".." in spec:
        out = _git(repo, "rev-list", "--reverse", "--first-parent", spec)
        commits = out.split()
        if not commits:
            raise SwishbenchError(f"--commits {spec}: names no commits in {repo}")
        return commits
    return [_rev(repo, spec)]


def _git(repo: Path, *args: str) -> str:
    r = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True)
    if r.returncode != 0:
        raise SwishbenchError(f"git {' '.join(args)} in {repo}: {r.stderr.strip()}")
    return r.stdout.strip()


def _rev(repo: Path, rev: str) -> str:
    return _git(repo, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")


def source_of(scene: str, commit: str) -> str:
    return f"history run {scene} @ {commit}"


def failed_record(commit: str, scene: str, machine: dict, reason: str, when: str | None, source: str) -> Record:
    return Record(kind="run", content_sha256=ingest.content_sha256({"failed": commit, "source": source,
                                                                     "machine": machine_key(machine)[0]}),
                  machine=machine, git_commit=commit, dirty=False, commit_time=when, scene=scene,
                  status="failed", reason=reason[-2000:], source=source)


def checkout(repo: Path, tree: Path, commit: str) -> None:
    """``commit`` in the backfill's one worktree: one path for every commit, so the files a
    commit does not change keep their compiled caches (numba keys its cache by the source
    file's path and time: a fresh tree a commit compiled everything again, ~10 s a run)."""
    if not (tree / ".git").exists():
        _git(repo, "worktree", "add", "--detach", "--force", str(tree), commit)
    else:
        _git(tree, "checkout", "--quiet", "--detach", "--force", commit)


def measure_commit(repo: Path, commit: str, scene: str, artifacts: Path, work: Path, cpu: int | None,
                   extra_args: list[str], timeout: float) -> tuple[dict | None, str]:
    """(the commit's run JSON, "") or (None, why it could not run)."""
    import json

    from swishbench.harness.gate import run_pinned

    tree = work / "tree"
    checkout(repo, tree, commit)
    out = work / f"{commit[:12]}.json"
    out.unlink(missing_ok=True)
    env = dict(os.environ, PYTHONPATH=str(tree), SWISHBENCH_SKIP_RATES="1")
    cmd = [sys.executable, "-m", "swishbench", "run", scene, "--json", str(out), "--artifacts", str(artifacts),
           *extra_args]
    try:
        code, _, stderr = run_pinned(cmd, env, cpu, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"did not finish within {timeout:g} s"
    if code != 0 or not out.is_file():
        tail = " | ".join(stderr.strip().splitlines()[-4:])
        return None, f"`swishbench run` exited {code}: {tail}"
    return json.loads(out.read_text()), ""


def backfill(repo: Path, scene: str, commits: list[str], store: Store, artifacts: Path,
             time_budget_s: float = 1200.0, repeat: int = 1, extra_args: list[str] | None = None,
             timeout: float = COMMIT_TIMEOUT_S, progress=None) -> dict:
    """Measure each of ``commits`` (``repeat`` times) into ``store``; returns a summary."""
    from swishbench.harness.gate import gate_cpu
    from swishbench.machine import machine_info

    if Path(scene).is_file():  # one spelling a scene file, for the resume: ./s.toml and s.toml are one
        scene = str(Path(scene).resolve())
    host = machine_info()
    host.pop("git", None)
    key = machine_key(host)[0]
    name = Path(scene).stem
    # This backfill's own records (a record's scene name is its scene file's [scene] name,
    # which the argument does not tell): resumed by their source, per commit and machine.
    mine = [r for r in store.records() if r.machine_key == key and (r.source or "").startswith(source_of(scene, ""))]
    done = {r.git_commit for r in mine if r.status == "failed"}
    counts: dict[str, int] = {}
    for r in mine:
        if r.status == "ok":
            counts[r.git_commit] = counts.get(r.git_commit, 0) + 1
    todo = [(c, i) for c in commits for i in range(counts.get(c, 0), repeat) if c not in done]
    t0, spent, summary = time.perf_counter(), [], {"measured": 0, "failed": 0, "skipped": len(commits) * repeat - len(todo),
                                                   "left": 0, "machine": key}
    cpu = gate_cpu()
    work = Path(tempfile.mkdtemp(prefix="swishbench-history-"))
    try:
        for n, (commit, _) in enumerate(todo):
            elapsed = time.perf_counter() - t0
            if spent and elapsed + float(np.median(spent)) > time_budget_s:
                summary["left"] = len(todo) - n
                break
            started = time.perf_counter()
            when = ingest.commit_time(commit, repo)
            data, why = measure_commit(repo, commit, scene, artifacts, work, cpu, extra_args or [], timeout)
            if data is None:
                store.add(failed_record(commit, name, host, why, when, source_of(scene, commit)))
                summary["failed"] += 1
                spent.append(time.perf_counter() - started)  # a failure's time counts against the budget too
                if progress:
                    progress(n + 1, len(todo), f"{commit[:10]} failed: {why[:80]}")
                continue
            record = ingest.from_dict(data, source_of(scene, commit), repo)
            own = record.machine
            # The identity is this machine's, as today's code records it; the rest is the commit's own.
            record.machine = {**host, **own, **{k: host.get(k) for k in IDENTITY},
                              "git": {"commit": commit, "dirty": False}}
            record.git_commit, record.dirty, record.commit_time = commit, False, when
            # (an older harness may not record its commit: two commits' equal results are two records)
            record.content_sha256 = ingest.content_sha256({"result": record.content_sha256, "commit": commit})
            store.add(record)
            summary["measured"] += 1
            spent.append(time.perf_counter() - started)
            if progress:
                progress(n + 1, len(todo), f"{commit[:10]} measured in {spent[-1]:.0f} s")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(work / "tree")], cwd=repo, capture_output=True)
        subprocess.run(["git", "worktree", "prune"], cwd=repo, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    summary["wall_s"] = time.perf_counter() - t0
    return summary
