"""`swishbench gate`: is this commit slower than its base, on this machine, now?

The base revision (a commit, or the merge-base of HEAD and a branch such as origin/main) is
checked out in a git worktree; base and head each run the scene in a **worker** process of
their own tree (``python -m swishbench gate-worker``, each tree on its own ``PYTHONPATH``:
:mod:`swishbench.harness.gate_worker`) that builds and warms the scene once and then
measures a round whenever asked. The gate asks them in turn, A B, B A, A B ... (never all
of A, then all of B): each pair of rounds is measured back to back, so the bursts of
interference of a shared machine hit both sides of a pair alike. Each worker's threads are
pinned, the same way on both sides (:func:`pin_threads`); where they cannot be, the gate
refuses to judge unless told ``allow_unpinned``. Pairs come in blocks, each a fresh pair
of workers. Per step and per statistic of a round (its p25, which skips stretches of
interference, and its trimmed mean, which sees a slowdown of one call in several), the blocks'
median log-ratios give a t-interval (:func:`swishbench.harness.stats.compare.compare_paired`)
at the familywise level over every gated step, statistic and planned look; the gate looks
at LOOKS blocks and stops at the first look where every step is judged
(:mod:`swishbench.harness.stats.compare`: one rule decides and stops).

The base is judged by the base's rules: the scene file and the accepted regressions are
the base's (an acceptance the head adds is refused unless reviewed); the head's differences
are named in the report. Exit codes: 0 judged, no regression; 1 a regression; 3 could not
judge (a worker failed or timed out, the base is out of reach, threads unpinned, a step
undecided when the budget ran out or measured on one side only); 2 bad input. A base
revision without the worker command is measured the older way: whole ``swishbench run``
processes, interleaved A B B A, one sample (its medians) a process.

Each side is measured by its own harness (the contract between revisions is the worker's
protocol and the ``swishbench run`` JSON). Where the measurement code itself differs
between the two revisions, the report says so: a ratio then includes a change of method.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swishbench.errors import CannotJudgeError, SwishbenchError
from swishbench.harness.records.reader import ResultSet, load
from swishbench.harness.stats import compare as cmp_mod

# The code that takes the samples: where a base and its head differ in it, a ratio includes
# a change of method. Both layouts' paths: a base from before the harness's folders kept it
# in the old files, and a file that only moved (git's rename, unchanged) is no change.
MEASUREMENT_CODE = ("swishbench/harness/measure/timing.py", "swishbench/harness/measure/columns.py",
                    "swishbench/harness/gate_worker.py", "swishbench/cli/gate_worker.py", "swishbench/thread_env.py")
MEASUREMENT_CODE_BEFORE_FOLDERS = ("swishbench/harness/timing.py", "swishbench/harness/measure.py",
                                   "swishbench/harness/commands.py")
ORDER = ("base", "head", "head", "base")  # ABBA: a linear drift cancels within each block
# Pairs one pair of worker processes measures before both are restarted. A process carries
# an offset for its life (where its stack and pages fall: the numba inference of gate.toml
# runs ~9 % faster or slower in about one process in four, steady within it, the same with
# its arrays page-placed), so the blocks, not the pairs, set the interval's width; a block
# costs its two workers' start (~1 s, side by side) plus ~0.7 s of ten pairs.
PAIRS_PER_BLOCK = 10
# The looks of the sequential design, in blocks: the verdict is taken at the first look at
# which every step is judged, or at the last the time budget reaches. The familywise
# correction counts every planned look (Bonferroni over looks and steps: valid for any
# stopping among them). Doubling: a step whose blocks spread as that inference's do (a
# block std ~8 %) needs ~100 blocks to read an A/A ratio as within 5 %, and most commits
# are judged at the first or second look.
LOOKS = (16, 32, 64, 128)
STATISTICS = {"p25": 1, "tmean": None}  # a round's figures gated: its p25 (QUANTILES index) and its tmean
PROCESS_LOOKS = (5, 10, 15)  # whole-process mode: processes a side at each look
READY_TIMEOUT_S = 900.0  # a worker builds the scene (a bake and training where not cached)
ROUND_TIMEOUT_S = 120.0


def process_gate(sides, scene, backends, artifacts, work, threshold, alpha, time_budget_s, stages, accepted,
                 progress, t0):
    """Whole ``swishbench run`` processes, interleaved A B B A, one figure a step each (its
    median), pinned as the workers' are; looks at PROCESS_LOOKS processes a side."""
    cpu = gate_cpu()
    for side in sides.values():  # untimed first process: bakes, trains, compiles into the caches
        run_process(side, scene, backends, artifacts, work / f"warm-{side.name}.json")
        side.seconds.clear()
    comparison, pairs, i = None, 0, 0
    for look in PROCESS_LOOKS:
        while pairs < look:
            for name in ORDER[(2 * pairs) % 4:(2 * pairs) % 4 + 2]:
                side = sides[name]
                side.results.append(run_process(side, scene, backends, artifacts, work / f"{name}-{i}.json", cpu=cpu))
                i += 1
            pairs += 1
            if progress:
                progress(pairs, None, time.perf_counter() - t0)
        comparison = cmp_mod.compare(sides["base"].results, sides["head"].results, threshold,
                                     alpha / len(PROCESS_LOOKS), accepted=accepted, steps=stages)
        per_pair = (time.perf_counter() - t0) / pairs
        nxt = next((n for n in PROCESS_LOOKS if n > look), None)
        if comparison.decided or comparison.regressions or nxt is None \
                or time.perf_counter() - t0 + per_pair * (nxt - look) > time_budget_s:
            break
    comparison.alpha = alpha
    return comparison, pairs


class GateError(SwishbenchError):
    """Bad input to the gate: not a git repository, no such revision, a dirty worktree (exit 2)."""


class CannotJudge(CannotJudgeError):
    """The gate ran but could not reach a verdict: a worker failed or timed out, the base is
    out of reach in a shallow clone, threads cannot be pinned (exit 3)."""


def _git(repo: Path, *args, check=True) -> str:
    r = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise GateError(f"git {' '.join(args)}: {r.stderr.strip() or r.stdout.strip()}")
    return r.stdout.strip()


def repository(path: Path) -> Path:
    try:
        return Path(_git(path, "rev-parse", "--show-toplevel"))
    except (GateError, FileNotFoundError):
        raise GateError(f"{path}: not inside a git repository (the gate checks the base out of it)") from None


def _commit(repo: Path, rev: str) -> str | None:
    r = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=repo,
                       capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 else None


def _shallow(repo: Path) -> bool:
    return _git(repo, "rev-parse", "--is-shallow-repository", check=False) == "true"


def resolve_base(repo: Path, rev: str) -> str:
    """The base commit of ``rev``: in a shallow clone (most CI checkouts) the history is
    deepened until it is there; a branch that HEAD does not contain (``origin/main`` under a
    feature branch) gives its merge-base with HEAD, so every commit of the change is gated."""
    sha = _commit(repo, rev)
    for depth in (1, 10, 100):
        if sha is not None or not _shallow(repo):
            break
        r = subprocess.run(["git", "fetch", "--quiet", f"--deepen={depth}"], cwd=repo, capture_output=True, text=True)
        if r.returncode != 0:
            raise CannotJudge(f"--base {rev}: not in this shallow clone, and `git fetch --deepen={depth}` failed "
                              f"({r.stderr.strip() or r.stdout.strip()}); fetch the base before gating")
        sha = _commit(repo, rev)
    if sha is None:
        if _shallow(repo):
            raise CannotJudge(f"--base {rev}: not in this shallow clone even after deepening it by 111 commits")
        raise GateError(f"--base {rev}: no such revision in {repo}")
    head = _commit(repo, "HEAD")
    ancestor = subprocess.run(["git", "merge-base", "--is-ancestor", sha, "HEAD"], cwd=repo).returncode == 0
    if head and not ancestor:
        merge = _git(repo, "merge-base", sha, "HEAD", check=False)
        if not merge:
            raise CannotJudge(f"--base {rev}: no common history with HEAD (a shallow clone? fetch more of it)")
        return merge
    return sha


def check_clean(repo: Path) -> None:
    dirty = _git(repo, "status", "--porcelain", "--untracked-files=no")
    if dirty:
        first = dirty.splitlines()[0]
        raise GateError(f"{repo}: the worktree has uncommitted changes ({first.strip()} ...); the head side is the "
                        "working tree, so commit or stash them first, or pass --allow-dirty")


@dataclass
class Side:
    name: str
    tree: Path
    results: list[ResultSet] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)


def run_process(side: Side, scene: Path, backends: list[str] | None, artifacts: Path, out: Path,
                env_extra: dict | None = None, timeout: float = 900, cpu: int | None = None) -> ResultSet:
    """One measurement process of one side; its result file. ``cpu``: pin its threads as
    the workers' are pinned (:func:`run_pinned`)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(side.tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               SWISHBENCH_SKIP_RATES="1", PYTHONDONTWRITEBYTECODE="1", **(env_extra or {}))
    cmd = [sys.executable, "-m", "swishbench", "run", str(scene), "--artifacts", str(artifacts), "--json", str(out)]
    if backends:
        cmd += ["--backends", ",".join(backends)]
    t0 = time.perf_counter()
    try:
        returncode, stdout, stderr = run_pinned(cmd, env, cpu, timeout)
    except subprocess.TimeoutExpired:
        raise CannotJudge(f"the {side.name} side ({side.tree}) did not finish {scene.name} within {timeout:g} s") from None
    side.seconds.append(time.perf_counter() - t0)
    if returncode != 0:
        tail = (stderr or stdout).strip().splitlines()[-3:]
        raise CannotJudge(f"the {side.name} side ({side.tree}) failed to run {scene.name}: " + " | ".join(tail))
    try:
        return load(out)
    except SwishbenchError as e:
        raise CannotJudge(f"the {side.name} side's result: {e}") from None


def run_pinned(cmd: list[str], env: dict, cpu: int | None, timeout: float = 900) -> tuple[int, str, str]:
    """Run ``cmd`` to its end: (exit code, stdout, stderr). With ``cpu``, its threads are
    pinned from outside as a worker's are (:func:`pin_threads`), and again as new threads
    appear (checked every 20 ms, less often while none do), so the pools it starts join the
    other CPUs. A whole process has no moment at which it is ready (it warms up and measures
    in one go), and unpinned, the vCPU the scheduler gives it reads as an offset of the
    whole process. Its main thread is pinned before it imports anything, so the thread
    pools would size themselves to that one CPU: their thread counts are passed as the
    machine's (``NUMBA_NUM_THREADS``, ``OMP_NUM_THREADS``, unless set)."""
    if cpu is not None:
        threads = str(len(os.sched_getaffinity(0)))
        env = {"NUMBA_NUM_THREADS": threads, "OMP_NUM_THREADS": threads, **env}
    proc = subprocess.Popen(cmd, cwd=tempfile.gettempdir(), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline, pinned, every_s = time.perf_counter() + timeout, frozenset(), 0.02
    while True:
        if cpu is not None:
            seen = frozenset(pin_threads(proc.pid, cpu, pinned))
            every_s = 0.02 if seen - pinned else min(0.5, 2 * every_s)
            pinned = seen
        try:
            stdout, stderr = proc.communicate(timeout=every_s if cpu is not None else timeout)
            return proc.returncode, stdout, stderr
        except subprocess.TimeoutExpired:
            if time.perf_counter() > deadline:
                proc.kill()
                proc.communicate()
                raise


def method_changed(repo: Path, base: str) -> list[str]:
    """The measurement-code files that differ between the base and the working tree."""
    r = subprocess.run(["git", "diff", "--find-renames", "--name-status", base, "--", *MEASUREMENT_CODE,
                        *MEASUREMENT_CODE_BEFORE_FOLDERS], cwd=repo, capture_output=True, text=True)
    changed = []
    for line in r.stdout.splitlines():
        status, *paths = line.split("\t")
        if status != "R100":  # moved and identical is the same method
            changed.append(paths[-1])
    return changed


def preflight(base_rev: str, repo_dir: Path | None = None, allow_dirty: bool = False) -> tuple[Path, str]:
    """(repository, base commit), or a GateError naming what is wrong (before any work)."""
    repo = repository(Path(repo_dir or Path.cwd()))
    base_sha = resolve_base(repo, base_rev)
    if not allow_dirty:
        check_clean(repo)
    return repo, base_sha


class Worker:
    """A gate-worker process of one tree. Every failure of it (it stops, answers late or
    answers what is not the protocol) is a :class:`CannotJudge`: a side that crashes is no pass."""

    def __init__(self, name: str, tree: Path, scene: Path, backends, artifacts: Path, log: Path,
                 cpu: int | None = None, wait: bool = True):
        self.name, self.tree, self.cpu = name, tree, cpu
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                   SWISHBENCH_SKIP_RATES="1", PYTHONDONTWRITEBYTECODE="1")
        cmd = [sys.executable, "-m", "swishbench", "gate-worker", str(scene), "--artifacts", str(artifacts)]
        if backends:
            cmd += ["--backends", ",".join(backends)]  # every revision's worker knows this spelling
        self.log = open(log, "w")
        self.proc = subprocess.Popen(cmd, cwd=tempfile.gettempdir(), env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True, bufsize=1)
        self.ready: dict | None = None
        self.rounds: list[dict] = []
        self.quantiles: list[dict] = []  # protocol >= 2: each round's (p10, p25) a step
        self.tmeans: list[dict] = []  # protocol >= 3: each round's trimmed mean a step
        if wait:
            self.wait_ready()

    def wait_ready(self) -> dict:
        """Wait for the worker's ``ready`` line, then pin its threads (its warm-up started them)."""
        if self.ready is None:
            self.ready = self._read(READY_TIMEOUT_S, "get ready")
            if self.cpu is not None:
                pin_threads(self.proc.pid, self.cpu)
        return self.ready

    def _stopped(self, doing: str) -> CannotJudge:
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.flush()
        tail = Path(self.log.name).read_text().strip().splitlines()[-3:]
        return CannotJudge(f"the {self.name} side's worker ({self.tree}) stopped before it could {doing} "
                           f"(exit {self.proc.returncode}): " + " | ".join(tail))

    def _read(self, timeout: float, doing: str) -> dict:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            self.proc.kill()
            raise CannotJudge(f"the {self.name} side's worker ({self.tree}) did not {doing} within {timeout:g} s")
        line = self.proc.stdout.readline()
        if not line:
            raise self._stopped(doing)
        try:
            got = json.loads(line)
        except json.JSONDecodeError:
            self.proc.kill()
            raise CannotJudge(f"the {self.name} side's worker ({self.tree}) wrote what is not its protocol: "
                              f"{line.strip()[:200]!r}") from None
        if not isinstance(got, dict):
            raise CannotJudge(f"the {self.name} side's worker: {line.strip()[:200]!r} is not a protocol message")
        return got

    def round(self) -> dict:
        try:
            self.proc.stdin.write("round\n")
            self.proc.stdin.flush()
        except OSError:
            raise self._stopped("measure a round") from None
        got = self._read(ROUND_TIMEOUT_S, "measure a round")
        if not isinstance(got.get("round"), dict):
            raise CannotJudge(f"the {self.name} side's worker answered a round with {str(got)[:200]}")
        self.rounds.append(got["round"])
        self.quantiles.append(got.get("quantiles") or {})
        self.tmeans.append(got.get("tmeans") or {})
        return got["round"]

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
                self.proc.wait(timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
        self.log.close()


def round_values(worker: "Worker", statistics: dict) -> dict:
    """A round's figures: ``{(column, step, statistic): us}`` for each statistic of
    ``statistics`` (name -> an index into the round's quantiles, or None for its trimmed
    mean). Interference only adds time, and comes as stretches in which a vCPU runs 1.3-2x
    slower: a low quantile skips the part of a round such a stretch covers; the trimmed mean
    sees what a low quantile cannot, a slowdown of one call in several."""
    out = {}
    for key in worker.rounds[-1]:
        column, step = key.split("|", 1)
        for name, index in statistics.items():
            if name == "median":
                out[(column, step, name)] = worker.rounds[-1][key]
            elif index is None:
                out[(column, step, name)] = worker.tmeans[-1][key]
            else:
                out[(column, step, name)] = worker.quantiles[-1][key][index]
    return out


def gate_cpu() -> int | None:
    """The CPU both sides' measuring threads are pinned to, or None where affinity is not
    available (or ``SWISHBENCH_GATE_PIN=0``). On the dev VM the two vCPUs run at different
    speeds at any moment (one 1.3-2x slower than the other for seconds at a time), and the
    scheduler keeps a process on one of them for long stretches: unpinned, two workers of
    the same code read as a per-process offset (std of the blocks' median log-ratio 12-24 %
    per step, against 3-10 % pinned, in a study since removed)."""
    if not hasattr(os, "sched_getaffinity") or os.environ.get("SWISHBENCH_GATE_PIN", "1") == "0":
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[0] if len(cpus) > 1 else None


def pin_threads(pid: int, cpu: int, done: frozenset = frozenset()) -> set[int]:
    """Pin a ready worker's threads (Linux): its main thread (the thread whose id is the
    process id: it runs the single-threaded steps and issues the parallel ones) to ``cpu``,
    and the threads its warm-up started (numba's, OpenMP's, torch's pools) to the other
    CPUs, so a pool thread never lands beside the main thread (one that did read 1.5x
    slower for a block). Applied from outside, so a base revision's worker is pinned the
    same way as the head's. Threads in ``done`` are left alone; returns the thread ids seen."""
    every = os.sched_getaffinity(0)
    rest = (every - {cpu}) or every
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [pid]
    for tid in tids:
        if tid in done:
            continue
        try:
            os.sched_setaffinity(tid, {cpu} if tid == pid else rest)
        except OSError:  # a thread that ended meanwhile
            pass
    return set(tids)


def has_worker(tree: Path) -> bool:
    """Whether the revision in ``tree`` has the gate-worker command."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-m", "swishbench", "gate-worker", "--help"], cwd=tempfile.gettempdir(),
                       env=env, capture_output=True, text=True)
    return r.returncode == 0


def _accuracy(ready: dict) -> dict:
    from swishbench.harness.records.reader import ACCURACY_KEYS

    out = {}
    for column, acc in (ready.get("accuracy") or {}).items():
        out[column] = {k: acc.get(k) for k in ACCURACY_KEYS}
        dev = acc.get("reference_deviation") or {}
        out[column]["reference_vertex_max_mm"] = dev.get("vertex_max_mm")
        out[column]["reference_normal_mean_deg"] = dev.get("normal_mean_deg")
    return out


def statistics_of(ready: dict) -> tuple[dict, list[str]]:
    """The round statistics both sides' workers send (by their ``ready`` lines' protocol),
    and a note for each one the base cannot give."""
    protocol = min(int(r.get("protocol", 1)) for r in ready.values())
    if protocol >= 3:
        return dict(STATISTICS), []
    if protocol == 2:
        return {"p25": STATISTICS["p25"]}, ["a worker sends no trimmed means (protocol 2): only each round's p25 "
                                            "is gated, which does not see a slowdown of one call in several"]
    return {"median": None}, ["a worker sends only round medians (protocol 1): each round's median is gated"]


def paired_gate(repo: Path, tree: Path, work: Path, scene: Path, backends, artifacts: Path, threshold: float,
                alpha: float, time_budget_s: float, stages, accepted, progress, looks=LOOKS) -> dict:
    """Rounds in pairs, base and head alternating, in blocks: each block is a fresh pair of
    worker processes (which side starts first alternates too), so an offset that one
    process carries for its life is sampled as often as there are blocks. The verdict is
    taken at LOOKS; between looks nothing is decided."""
    t0 = time.perf_counter()
    cpu = gate_cpu()
    series: dict[str, dict] = {"base": {}, "head": {}}
    blocks: list[int] = []
    ready: dict = {}
    statistics, notes = None, []
    comparison, pairs, block = None, 0, 0
    block_s: list[float] = []  # each block's seconds (the first one's include the build, so left out below)
    for look in looks:
        while block < look:
            started = time.perf_counter()
            order = ("base", "head") if block % 2 == 0 else ("head", "base")
            workers = {}
            try:
                # Both start at once (a process each, nothing is measured meanwhile): a block's
                # seconds are mostly its two workers' start, and blocks are what the verdict needs.
                for name in order:
                    workers[name] = Worker(name, tree if name == "base" else repo, scene, backends, artifacts,
                                           work / f"{name}-{block}.log", cpu=cpu, wait=False)
                for name in order:
                    ready.setdefault(name, workers[name].wait_ready())
                if statistics is None:  # both sides' protocols are known from the first pair of workers on
                    statistics, notes = statistics_of(ready)
                for i in range(PAIRS_PER_BLOCK):
                    for name in (order if i % 2 == 0 else order[::-1]):
                        workers[name].round()
                        for key, value in round_values(workers[name], statistics).items():
                            series[name].setdefault(key, []).append(value)
                    blocks.append(block)
                    pairs += 1
            finally:
                for w in workers.values():
                    w.close()
            block += 1
            block_s.append(time.perf_counter() - started)
            if progress:
                progress(pairs, None, time.perf_counter() - t0)
        comparison = cmp_mod.compare_paired(series["base"], series["head"], threshold, alpha, accepted,
                                            steps=stages, min_blocks=looks[0], blocks=np.asarray(blocks),
                                            looks=len(looks))
        widths = [s.ci[1] / s.ci[0] - 1 for s in comparison.steps if s.ci]
        if progress:
            progress(pairs, max(widths) if widths else None, time.perf_counter() - t0)
        # A regression at any look is a verdict (each look's intervals hold at the familywise
        # level over every look), as is every step judged; else go on while the budget allows.
        per_block = float(np.median(block_s[1:] or block_s))
        # The budget is of measuring: the first block's build (bake, training, compile) is not in it.
        spent = time.perf_counter() - t0 - max(0.0, block_s[0] - per_block)
        nxt = next((n for n in looks if n > look), None)
        if comparison.decided or any(s.verdict == "slower" and not s.accepted for s in comparison.steps) \
                or nxt is None or spent + per_block * (nxt - look) > time_budget_s:
            break
    comparison.warnings += notes
    if comparison.unjudged and not comparison.regressions:  # (a regression is exit 1 whatever else is open)
        end = "the last look" if block >= looks[-1] else f"the time budget ({time_budget_s:g} s)"
        comparison.cannot_judge.append(f"{end} ended the gate at {block} blocks with {len(comparison.unjudged)} "
                                       "step(s) not judged")
    cmp_mod.compare_accuracy(comparison, _accuracy(ready["base"]), _accuracy(ready["head"]), accepted)
    arts = {name: {a["asset"]: (a.get("bake_sha256"), a.get("model_sha256")) for a in r.get("artifacts", [])}
            for name, r in ready.items()}
    changed = [a for a in arts["base"] if arts["head"].get(a) not in (None, arts["base"][a])]
    if changed:
        comparison.warnings.append(f"the artifacts differ (bake or model sha256 of {', '.join(changed)}): the "
                                   "accuracy changes include a different bake or model, not only the runtime")
    return {"mode": "paired rounds", "pairs": pairs, "blocks": block, "comparison": comparison,
            "machine": ready["head"].get("machine") or {},
            "round_statistic": "+".join(statistics), "pinned_cpu": cpu,
            "processes": {"base": block, "head": block}, "wall_s": time.perf_counter() - t0}


def base_rules(repo: Path, tree: Path, scene: Path, accepted: Path | None, reviewed: bool) -> tuple[Path, list, list]:
    """The scene and the accepted regressions the base's rules give: (scene path, entries,
    notes). The scene is the base's copy where the base has one (a head that edits it is
    judged by the base's; a new scene is the head's, named so); acceptances are the base's,
    and one the head adds counts only where ``reviewed``."""
    from swishbench.config import accepted_regressions_path

    notes = []
    try:
        rel = scene.resolve().relative_to(repo.resolve())
    except ValueError:
        rel = None  # a scene outside the repository (or a shipped one): the same file for both sides
    if rel is not None:
        # a shipped scene before bench_configs/ had folders lay at bench_configs/NAME
        candidates = [tree / rel] + ([tree / "bench_configs" / rel.name] if rel.parts[0] == "bench_configs" else [])
        base_scene = next((c for c in candidates if c.is_file()), candidates[0])
        if base_scene.is_file():
            if base_scene.read_bytes() != scene.read_bytes():
                notes.append(f"the head changes {rel}: both sides measured the base's")
            scene = base_scene
        else:
            notes.append(f"{rel} is new in the head: both sides measured the head's")
    head_path = accepted if accepted is not None else accepted_regressions_path(repo)
    base_path = accepted_regressions_path(tree)
    base_entries = cmp_mod.load_accepted(base_path) if base_path.is_file() else []
    head_entries = cmp_mod.load_accepted(head_path) if head_path.is_file() else []
    added = [e for e in head_entries if e not in base_entries]
    entries = list(base_entries)
    if added and reviewed:
        entries += added
        notes.append(f"{len(added)} acceptance(s) added by the head applied (--reviewed-acceptances): "
                     + "; ".join(f"{e['backend']} {e['stage']}: {e['what']}" for e in added))
    elif added:
        notes.append(f"{len(added)} acceptance(s) added by the head not applied (the base's rules judge it; "
                     "pass --reviewed-acceptances once reviewed): "
                     + "; ".join(f"{e['backend']} {e['stage']}: {e['what']}" for e in added))
    return scene, entries, notes


def gate(scene: Path, base_rev: str, repo_dir: Path | None = None, threshold: float = 0.10, alpha: float = 0.05,
         time_budget_s: float = 300.0, stages: list[str] | None = None, backends: list[str] | None = None,
         artifacts: Path | None = None, allow_dirty: bool = False, allow_unpinned: bool = False,
         accepted: Path | None = None, reviewed_acceptances: bool = False, progress=None,
         keep: Path | None = None, looks: tuple[int, ...] = LOOKS) -> dict:
    repo, base_sha = preflight(base_rev, repo_dir, allow_dirty)
    if gate_cpu() is None and not allow_unpinned:
        raise CannotJudge("the measuring threads cannot be pinned here (one usable CPU, no thread affinity, or "
                          "SWISHBENCH_GATE_PIN=0); unpinned, the gate's error rates are not the measured ones: "
                          "pass --allow-unpinned to gate anyway, named so in the report")
    scene = Path(scene).resolve()
    work = Path(tempfile.mkdtemp(prefix="swishbench-gate-"))
    tree = work / "base"
    _git(repo, "worktree", "add", "--detach", str(tree), base_sha)
    artifacts = Path(artifacts or work / "artifacts")
    sides = {"base": Side("base", tree), "head": Side("head", repo)}
    t0 = time.perf_counter()
    try:
        scene, accepted_entries, rule_notes = base_rules(repo, tree, scene, accepted, reviewed_acceptances)
        if has_worker(tree) and has_worker(repo):
            paired = paired_gate(repo, tree, work, scene, backends, artifacts, threshold, alpha, time_budget_s,
                                 stages, accepted_entries, progress, looks)
            comparison, pairs, mode = paired["comparison"], paired["pairs"], paired["mode"]
            how = {"round_statistic": paired["round_statistic"], "pinned_cpu": paired["pinned_cpu"],
                   "blocks": paired["blocks"], "machine": paired["machine"]}
        else:
            from swishbench.machine import machine_info

            how = {"round_statistic": "median of a process", "pinned_cpu": gate_cpu(), "machine": machine_info()}
            comparison, pairs = process_gate(sides, scene, backends, artifacts, work, threshold, alpha, time_budget_s,
                                             stages, accepted_entries, progress, t0)
            mode = "whole processes (the base has no gate-worker)"
        comparison.warnings += rule_notes
        if how["pinned_cpu"] is None:
            comparison.warnings.insert(0, "UNPINNED (--allow-unpinned): the measuring threads were not pinned; the "
                                          "gate's measured error rates do not hold")
        changed = method_changed(repo, base_sha)
        if changed:
            comparison.warnings.append("the measurement code differs between base and head (" + ", ".join(changed)
                                       + "): the ratios include that change of method")
        if keep:
            keep.mkdir(parents=True, exist_ok=True)
            for f in work.glob("*.json"):
                shutil.copy(f, keep / f.name)
        return {"schema": "swishbench.gate/2", "base": base_rev, "base_sha": base_sha,
                "head_sha": _git(repo, "rev-parse", "HEAD"),
                "head_dirty": bool(_git(repo, "status", "--porcelain")),
                "scene": str(scene), "pairs": pairs, "mode": mode,
                "processes": {k: max(1, len(v.results)) for k, v in sides.items()},
                "process_seconds": {k: v.seconds for k, v in sides.items()}, "wall_s": time.perf_counter() - t0,
                "comparison": comparison, **how, "resolved": comparison.decided,
                "exit_code": comparison.exit_code(), "why_not_judged": comparison.why_not_judged()}
    finally:
        _git(repo, "worktree", "remove", "--force", str(tree), check=False)
        shutil.rmtree(work, ignore_errors=True)


def to_json(result: dict) -> str:
    out = dict(result)
    out["comparison"] = result["comparison"].as_dict()
    return json.dumps(out, indent=1)
