"""`swishbench gate`: is this commit slower than its base, on this machine, now?

The base revision is checked out in a git worktree; base and head each run the scene in
a **worker** process of their own tree (``python -m swishbench gate-worker``, each tree on
its own ``PYTHONPATH``: :mod:`swishbench.harness.gate_worker`) that builds and warms the
scene once and then measures a round whenever asked. The gate asks them in turn, A B, B A,
A B ... (never all of A, then all of B): each pair of rounds is measured back to back, a
fraction of a second apart, so the bursts of interference of a shared machine hit both
sides of a pair alike. Once ready, each worker's threads are pinned, the same way on both
sides (:func:`pin_threads`): the two vCPUs of the dev VM run at different speeds at any
moment, and unpinned workers inherit whichever one the scheduler gave them. Pairs come in
blocks, each a fresh pair of workers. Per step, each round's p25 (its median where the
base's worker is older), the pairs' log-ratios give the ratio, an interval that resamples
blocks and the Wilcoxon signed-rank p over the blocks' medians
(:func:`swishbench.harness.stats.compare.compare_paired`); the gate adds blocks until every step
is decided or the time budget is spent, then gives the verdict: exit 1 on a significant
regression beyond the threshold (speed or accuracy), 0 otherwise, 2 on bad input (no such
revision, a dirty worktree). A base revision without the worker command is measured the
older way: whole ``swishbench run`` processes, interleaved A B B A, one sample a process.
The false alarms and power of these rules are measured by `benchmarks/gate_statistics.py`.

Each side is measured by its own harness (the contract between revisions is the worker's
protocol and the ``swishbench run`` JSON). Where the measurement code itself differs
between the two revisions, the report says so: a ratio then includes a change of method.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swishbench.errors import SwishbenchError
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
PAIRED_MIN = 40  # pairs of rounds before a verdict (benchmarks/gate_statistics.py)
PAIRS_PER_BLOCK = 5  # pairs one pair of worker processes measures before both are restarted
# Worker pairs before a verdict. Wilcoxon over n blocks at p < 0.01 needs all 8 blocks to
# agree at n = 8 (one block with a stretch of slow rounds on one side vetoes it); at 16 the
# block of largest rank may disagree.
MIN_BLOCKS = 16
ROUND_STATISTIC = 1  # index into a protocol-2 round's quantiles: its p25 (QUANTILES in gate_worker)
PAIRED_MAX = 400  # at most (a pair of rounds of the gate scene takes ~0.16 s on 2 cores)


def process_gate(sides, scene, backends, artifacts, work, threshold, alpha, time_budget_s, stages, accepted,
                 min_samples, max_pairs, progress, t0):
    """Whole ``swishbench run`` processes, interleaved A B B A, one sample (its medians)
    each, their threads pinned as the workers' are."""
    cpu = gate_cpu()
    for side in sides.values():  # untimed first process: bakes, trains, compiles into the caches
        run_process(side, scene, backends, artifacts, work / f"warm-{side.name}.json")
        side.seconds.clear()
    pairs, comparison, i = 0, None, 0
    while pairs < max_pairs:
        for name in ORDER[(2 * pairs) % 4:(2 * pairs) % 4 + 2]:
            side = sides[name]
            side.results.append(run_process(side, scene, backends, artifacts, work / f"{name}-{i}.json", cpu=cpu))
            i += 1
        pairs += 1
        if pairs < min_samples:
            if progress:
                progress(pairs, None, time.perf_counter() - t0)
            continue
        comparison = cmp_mod.compare(process_medians(sides["base"].results), process_medians(sides["head"].results),
                                     threshold, alpha, accepted=accepted, steps=stages)
        # Whole processes stop only on narrow intervals: with 5 a side one Mann-Whitney
        # p (0.008 when the samples do not overlap) already passes alpha 0.01, and stopping
        # as soon as an interval clears 1 + threshold would let that luck decide.
        if enough(comparison, threshold, pairs, t0, time_budget_s, progress, rule=narrow):
            break
    if comparison is None:
        raise GateError(f"the time budget ({time_budget_s:g} s) ran out before {min_samples} processes a side")
    return comparison, pairs


def decided(comparison, threshold: float) -> bool:
    """Whether more pairs could change the gate's answer: every step's interval lies wholly
    below 1 + threshold (not slower beyond it) or wholly above (slower). A 7x speed-up needs
    no narrow interval to pass, and a noisy step that plainly did not slow down needs none
    either; an interval straddling 1 + threshold does."""
    cis = [s.ci for s in comparison.steps]
    return bool(cis) and all(ci is not None and (ci[1] < 1 + threshold or ci[0] > 1 + threshold) for ci in cis)


def narrow(comparison, threshold: float) -> bool:
    """Every step's interval narrower than the threshold (the whole-process mode's rule)."""
    cis = [s.ci for s in comparison.steps]
    return bool(cis) and all(ci is not None and ci[1] - ci[0] < threshold for ci in cis)


def enough(comparison, threshold: float, pairs: int, t0: float, time_budget_s: float, progress,
           rule=None) -> bool:
    """After a pair: report progress; stop when ``rule`` (default :func:`decided`) holds or
    another pair would pass the time budget."""
    widths = [s.ci[1] - s.ci[0] for s in comparison.steps if s.ci]
    if progress:
        progress(pairs, max(widths) if widths else None, time.perf_counter() - t0)
    per_pair = (time.perf_counter() - t0) / pairs
    return (rule or decided)(comparison, threshold) or time.perf_counter() - t0 + per_pair > time_budget_s


class GateError(SwishbenchError):
    """The gate cannot run: not a git repository, no such revision, a dirty worktree."""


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


def resolve_base(repo: Path, rev: str) -> str:
    r = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=repo,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise GateError(f"--base {rev}: no such revision in {repo}")
    return r.stdout.strip()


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
    returncode, stdout, stderr = run_pinned(cmd, env, cpu, timeout)
    side.seconds.append(time.perf_counter() - t0)
    if returncode != 0:
        tail = (stderr or stdout).strip().splitlines()[-3:]
        raise GateError(f"the {side.name} side ({side.tree}) failed to run {scene.name}: " + " | ".join(tail))
    return load(out)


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


def process_medians(results: list[ResultSet]) -> ResultSet:
    """One sample per process and step: that process's median."""
    import numpy as np

    out = ResultSet(source=f"{len(results)} processes", kind="gate", machine=results[0].machine,
                    calibration_us=results[0].calibration_us, scene=results[0].scene)
    for key in results[0].keys():
        values = [float(np.median(r.samples[key])) for r in results if key in r.samples]
        if len(values) == len(results):
            out.samples[key] = values
            out.per_player[key] = results[0].per_player[key]
    out.accuracy = results[0].accuracy  # deterministic for given artifacts and code
    out.artifacts = results[0].artifacts
    return out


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
    """A gate-worker process of one tree."""

    def __init__(self, name: str, tree: Path, scene: Path, backends, artifacts: Path, log: Path,
                 cpu: int | None = None):
        self.name, self.tree = name, tree
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                   SWISHBENCH_SKIP_RATES="1", PYTHONDONTWRITEBYTECODE="1")
        cmd = [sys.executable, "-m", "swishbench", "gate-worker", str(scene), "--artifacts", str(artifacts)]
        if backends:
            cmd += ["--backends", ",".join(backends)]
        self.log = open(log, "w")
        self.proc = subprocess.Popen(cmd, cwd=tempfile.gettempdir(), env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True, bufsize=1)
        self.ready = self._read()
        self.rounds: list[dict] = []
        self.quantiles: list[dict] = []  # protocol 2: each round's (p10, p25) a step
        if cpu is not None:
            pin_threads(self.proc.pid, cpu)

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(timeout=30)
            self.log.flush()
            tail = Path(self.log.name).read_text().strip().splitlines()[-3:]
            raise GateError(f"the {self.name} side's worker ({self.tree}) stopped: " + " | ".join(tail))
        return json.loads(line)

    def round(self) -> dict:
        self.proc.stdin.write("round\n")
        self.proc.stdin.flush()
        got = self._read()
        if "round" not in got:
            raise GateError(f"the {self.name} side's worker: {got}")
        self.rounds.append(got["round"])
        self.quantiles.append(got.get("quantiles") or {})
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


def round_values(worker: "Worker", quantile: int | None) -> dict:
    """A round's figure a step: its p25 (``quantile``, an index into the round's
    quantiles) where both sides' workers send quantiles (protocol 2), else its median.
    Interference only adds time, and on the dev VM it comes as stretches in which a vCPU
    runs 1.3-2x slower; a low quantile of the round's samples skips the part
    of a round such a stretch covers, where the median follows it once it covers half
    (per-pair spread of the log-ratio 0.15-0.20 against 0.15-0.25 for the median,
    `benchmarks/gate_statistics.py`)."""
    if quantile is None:
        return dict(worker.rounds[-1])
    quantiles = worker.quantiles[-1]
    return {k: quantiles[k][quantile] for k in worker.rounds[-1]}


def gate_cpu() -> int | None:
    """The CPU both sides' measuring threads are pinned to, or None where affinity is not
    available (or ``SWISHBENCH_GATE_PIN=0``). On the dev VM the two vCPUs run at different
    speeds at any moment (one 1.3-2x slower than the other for seconds at a time), and the
    scheduler keeps a process on one of them for long stretches: unpinned, two workers of
    the same code read as a per-process offset (std of the blocks' median log-ratio 12-24 %
    per step, against 3-10 % pinned: `benchmarks/gate_statistics.py`)."""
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


def paired_gate(repo: Path, base_sha: str, tree: Path, work: Path, scene: Path, backends, artifacts: Path,
                threshold: float, alpha: float, time_budget_s: float, stages, accepted, min_pairs: int,
                max_pairs: int, progress) -> dict:
    """Rounds in pairs, base and head alternating, in blocks: each block is a fresh pair of
    worker processes (which side starts first alternates too), so an offset that one
    process carries for its life is sampled as often as there are blocks."""
    t0 = time.perf_counter()
    cpu = gate_cpu()
    series = {"base": [], "head": []}
    blocks: list[int] = []
    ready = {}
    comparison, pairs, block = None, 0, 0
    min_pairs = max(min_pairs, MIN_BLOCKS * PAIRS_PER_BLOCK)
    while pairs < max_pairs:
        order = ("base", "head") if block % 2 == 0 else ("head", "base")
        workers = {}
        try:
            for name in order:
                workers[name] = Worker(name, tree if name == "base" else repo, scene, backends, artifacts,
                                       work / f"{name}-{block}.log", cpu=cpu)
                ready.setdefault(name, workers[name].ready)
            if block == 0:  # both sides' protocols are known from the first pair of workers on
                both_quantiles = min(int(r.get("protocol", 1)) for r in ready.values()) >= 2
                statistic = ROUND_STATISTIC if both_quantiles else None
            for i in range(PAIRS_PER_BLOCK):
                for name in (order if i % 2 == 0 else order[::-1]):
                    workers[name].round()
                    series[name].append(round_values(workers[name], statistic))
                blocks.append(block)
                pairs += 1
        finally:
            for w in workers.values():
                w.close()
        block += 1
        if pairs < min_pairs:
            if progress:
                progress(pairs, None, time.perf_counter() - t0)
            continue
        keys = [tuple(k.split("|", 1)) for k in series["base"][0]]
        per_key = {name: {key: [r["|".join(key)] for r in rounds if "|".join(key) in r] for key in keys}
                   for name, rounds in series.items()}
        comparison = cmp_mod.compare_paired(per_key["base"], per_key["head"], threshold, alpha, accepted,
                                            steps=stages, min_pairs=min_pairs, blocks=np.asarray(blocks))
        if enough(comparison, threshold, pairs, t0, time_budget_s, progress):
            break
    if comparison is None:
        raise GateError(f"the time budget ({time_budget_s:g} s) ran out before {min_pairs} pairs of rounds")
    cmp_mod.compare_accuracy(comparison, _accuracy(ready["base"]), _accuracy(ready["head"]), accepted)
    arts = {name: {a["asset"]: (a.get("bake_sha256"), a.get("model_sha256")) for a in r.get("artifacts", [])}
            for name, r in ready.items()}
    changed = [a for a in arts["base"] if arts["head"].get(a) not in (None, arts["base"][a])]
    if changed:
        comparison.warnings.append(f"the artifacts differ (bake or model sha256 of {', '.join(changed)}): the "
                                   "accuracy changes include a different bake or model, not only the runtime")
    return {"mode": "paired rounds", "pairs": pairs, "blocks": block, "comparison": comparison,
            "round_statistic": "p25" if statistic is not None else "median", "pinned_cpu": cpu,
            "processes": {"base": block, "head": block}, "wall_s": time.perf_counter() - t0}


def gate(scene: Path, base_rev: str, repo_dir: Path | None = None, threshold: float = 0.10, alpha: float = 0.01,
         time_budget_s: float = 300.0, stages: list[str] | None = None, backends: list[str] | None = None,
         artifacts: Path | None = None, min_samples: int = cmp_mod.MIN_SAMPLES, max_pairs: int = 30,
         allow_dirty: bool = False, accepted: Path | None = None, progress=None, keep: Path | None = None) -> dict:
    repo, base_sha = preflight(base_rev, repo_dir, allow_dirty)
    scene = Path(scene).resolve()
    work = Path(tempfile.mkdtemp(prefix="swishbench-gate-"))
    tree = work / "base"
    _git(repo, "worktree", "add", "--detach", str(tree), base_sha)
    artifacts = Path(artifacts or work / "artifacts")
    sides = {"base": Side("base", tree), "head": Side("head", repo)}
    t0 = time.perf_counter()
    accepted_entries = cmp_mod.load_accepted(accepted)
    try:
        if has_worker(tree) and has_worker(repo):
            paired = paired_gate(repo, base_sha, tree, work, scene, backends, artifacts, threshold, alpha,
                                 time_budget_s, stages, accepted_entries, max(min_samples, PAIRED_MIN), PAIRED_MAX,
                                 progress)
            comparison, pairs, mode = paired["comparison"], paired["pairs"], paired["mode"]
            how = {"round_statistic": paired["round_statistic"], "pinned_cpu": paired["pinned_cpu"]}
        else:
            how = {"round_statistic": "median of a process", "pinned_cpu": gate_cpu()}
            comparison, pairs = process_gate(sides, scene, backends, artifacts, work, threshold, alpha, time_budget_s,
                                             stages, accepted_entries, min_samples, max_pairs, progress, t0)
            mode = "whole processes (the base has no gate-worker)"
        changed = method_changed(repo, base_sha)
        if changed:
            comparison.warnings.append("the measurement code differs between base and head (" + ", ".join(changed)
                                       + "): the ratios include that change of method")
        if keep:
            keep.mkdir(parents=True, exist_ok=True)
            for f in work.glob("*.json"):
                shutil.copy(f, keep / f.name)
        return {"schema": "swishbench.gate/1", "base": base_rev, "base_sha": base_sha,
                "head_sha": _git(repo, "rev-parse", "HEAD"),
                "head_dirty": bool(_git(repo, "status", "--porcelain", "--untracked-files=no")),
                "scene": str(scene), "pairs": pairs, "mode": mode,
                "processes": {k: max(1, len(v.results)) for k, v in sides.items()},
                "process_seconds": {k: v.seconds for k, v in sides.items()}, "wall_s": time.perf_counter() - t0,
                "comparison": comparison, **how,
                "resolved": (decided if mode == "paired rounds" else narrow)(comparison, threshold)}
    finally:
        _git(repo, "worktree", "remove", "--force", str(tree), check=False)
        shutil.rmtree(work, ignore_errors=True)


def to_json(result: dict) -> str:
    out = dict(result)
    out["comparison"] = result["comparison"].as_dict()
    return json.dumps(out, indent=1)
