"""Bake orchestration: poses -> batches -> solver -> committed shards -> one HDF5 per asset.

What is the same for every executor lives here: the cached-file check, the manifest of an
interrupted bake, the commit of a batch as a shard and the final assembly (``BakeJob``).
An executor only bakes the batches a job still misses and hands each result to
``BakeJob.commit``: ``LocalExecutor`` in this process (the solve of batch i+1 overlapped
with the targets of batch i), ``DaskExecutor`` (:mod:`swishbench.pipeline.bake.dask_executor`) on a
Dask cluster. Shards are keyed by batch index and the assembly reads them in pose order,
so the file's bytes do not depend on the executor.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from swishbench.backends import get_backend
from swishbench.backends.registry import probe
from swishbench.config import Config, asset_identity
from swishbench.errors import ExecutorError, SwishbenchError
from swishbench.pipeline.bake import bakefile
from swishbench.pipeline.bake.bakefile import bake_path
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import PoseSet, sample_poses
from swishbench.pipeline.bake.normalmap import enable_fft_cache
from swishbench.rig import angles_to_quats
from swishbench.pipeline.bake.simulate import (FLAG_NOT_FINITE, FLAG_NOT_SETTLED, FLAG_PENETRATING, BatchResult,
                                          PROTOCOL_CLOCK, concat_results, run_protocol, targets)

# progress(asset, poses done, poses total, poses committed per worker name)
Progress = Callable[[str, int, int, dict], None]


@dataclass
class BakeReport:
    asset: str
    path: Path
    backend: str
    poses: int
    sim_vertices: int
    game_vertices: int
    substeps_per_pose: int
    wall_s: float
    baked_poses: int  # poses simulated in this call (the rest were committed earlier)
    cached: bool = False
    flagged: dict = field(default_factory=dict)
    max_penetration_m: float = 0.0
    max_residual_mps: float = 0.0
    # dask: solver_s and targets_s are summed over the workers (they may exceed wall_s)
    solver_s: float = 0.0  # time in the transition protocol (solver steps + host kinematics)
    # the protocol's split (simulate.PROTOCOL_CLOCK): kinematics computed (mostly hidden behind
    # the steps), the part waited for, the solver's frames, the state's copies
    solver_split: dict = field(default_factory=dict)
    # targets_s: offsets, normal maps, checks: the target tasks' own time, summed over the
    # thread pool's tasks (local) or the workers (dask), so it may exceed wall_s
    targets_s: float = 0.0
    write_s: float = 0.0  # shards and the final file's rows (local: on the commit thread), the file's close
    # local: the solver's wait for the commit thread (the previous batch's targets and
    # write); the rest of targets_s and write_s ran behind the solver
    commit_wait_s: float | None = None
    finish_s: float | None = None  # after the last batch: the dynamic animations and the file's close
    setup_s: float | None = None  # the asset's cloth, rig and poses built, committed shards checked
    load_s: float | None = None  # local: the solver built and its kernels loaded (compiled on a cold cache)
    executor: str = "local"
    worker_poses: dict = field(default_factory=dict)  # dask: poses baked by each worker in this call
    dynamic_shape: tuple = ()  # (animations, frames) of the file's /dynamic group; () where it has none
    dynamic_flagged: int = 0  # dynamic animations with a frame not finite

    @property
    def poses_per_s(self) -> float:
        return self.baked_poses / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def throughput(self) -> float:
        """pose x sim-vertex x substep per second."""
        return self.poses_per_s * self.sim_vertices * self.substeps_per_pose

    def as_dict(self) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}
        d.update(poses_per_s=self.poses_per_s, throughput_pose_vertex_substep_per_s=self.throughput)
        return d


# Poses per targets task: small, so a 256-pose batch is 64 tasks spread over up to 16
# cores in several rounds and a task's arrays (about 1 MB each a pose at production's
# 352 x 360 texels) stay in cache; 16 poses a task were no faster on the dev VM
# (benchmarks/bake_targets.py --chunks; results/bake_targets_*.json); and large enough to
# amortise numpy's per-call cost.
# Results do not depend on it (each pose is independent; tests/test_bake.py).
TARGET_CHUNK = 4


def target_workers() -> int:
    try:
        return max(1, min(16, len(os.sched_getaffinity(0))))
    except AttributeError:
        return max(1, min(16, os.cpu_count() or 1))


def batch_ranges(n: int, size: int) -> list[tuple[int, int]]:
    return batch_ranges_from(0, n, size)


def batch_ranges_from(lo: int, hi: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(a + size, hi)) for a in range(lo, hi, size)]


def build_solver(setup: AssetSetup, backend: str, device: str, precision: str = "float64"):
    """The cloth solver step of ``backend`` on ``device`` for one asset, in ``precision``
    (float64, or float32 where the backend lists it in ``cloth_precisions``)."""
    b = get_backend(backend)
    if precision == "float64":
        return b.cloth_solver(setup.model, device)
    offered = tuple(getattr(b, "cloth_precisions", ("float64",)))
    if precision not in offered:
        raise SwishbenchError(f"bake.precision = {precision!r}: the {backend} cloth solver offers "
                              f"{', '.join(offered)}")
    return b.cloth_solver(setup.model, device, precision=precision)


def submit_targets(pool: ThreadPoolExecutor, setup: AssetSetup, angles: np.ndarray, x: np.ndarray, v: np.ndarray):
    """The targets of a solved batch as futures of TARGET_CHUNK poses each, in pose order;
    each gives (BatchResult, the task's own seconds)."""
    fft = setup.config.normal_map.fft
    enable_fft_cache(fft)  # from this long-lived thread, not a pool worker
    # One FFT thread a task: the pool already runs a task per core, and every task asking
    # pyFFTW for every core oversubscribes the host (16 x 16 threads on a 16-core one).
    return [pool.submit(_timed_targets, setup, angles[a:b], x[a:b], v[a:b], fft, 1)
            for a, b in batch_ranges(len(angles), TARGET_CHUNK)]


def _timed_targets(*args):
    t0 = time.perf_counter()
    result = targets(*args)
    return result, time.perf_counter() - t0


def gather_targets(futures) -> tuple[BatchResult, float]:
    """One BatchResult of a batch's target futures (submit_targets), and their tasks' seconds."""
    parts = [f.result() for f in futures]
    return concat_results([r for r, _ in parts]), sum(t for _, t in parts)


def _check_manifest(parts: Path, manifest: dict, resume: bool) -> None:
    path = parts / "manifest.json"
    if not path.exists():
        return
    if not resume:
        raise SwishbenchError(
            f"{parts}: an interrupted bake is here; pass --resume to continue it, "
            f"or --force to discard it and start again"
        )
    old = json.loads(path.read_text())
    if old.get("asset_hash") != manifest["asset_hash"]:
        raise SwishbenchError(
            f"{parts}: the interrupted bake used another configuration (asset hash "
            f"{old.get('asset_hash')} != {manifest['asset_hash']}); use --force to discard it"
        )
    if old.get("batches") != manifest["batches"]:
        raise SwishbenchError(
            f"{parts}: the interrupted bake used batches of {old['batches'][0][1]} poses, this one "
            f"{manifest['batches'][0][1]}; resume with the same bake.batch, or use --force"
        )


@dataclass
class BakeJob:
    """One asset's bake in progress: what is fixed, which batches are committed, the timings.

    ``commit`` is the only writer of the asset's shards; when the last batch is in it
    assembles the final file and sets ``report``.
    """

    cfg: Config
    asset: str
    asset_hash: str
    identity_json: str
    setup: AssetSetup
    poses: PoseSet
    batches: list[tuple[int, int]]
    final: Path
    parts: Path
    committed: set[int]
    t0: float
    progress: Progress | None = None
    executor: str = "local"
    baked: int = 0
    timing: dict = field(default_factory=lambda: {"solver_s": 0.0, "targets_s": 0.0, "write_s": 0.0})
    worker_poses: dict = field(default_factory=dict)
    backend_version: str = ""  # set by the executor when the solver runs elsewhere (dask workers)
    report: BakeReport | None = None
    # The final file fed batch by batch as batches commit (open_assembly; the local
    # executor), else None and finish() assembles it from the shards.
    assembly: bakefile.Assembler | None = None
    assembled: int = 0  # batches written into ``assembly``, in batch order

    @property
    def backend_label(self) -> str:
        return self.cfg.bake.solver_label

    @property
    def missing(self) -> list[int]:
        return [i for i in range(len(self.batches)) if i not in self.committed]

    @property
    def poses_done(self) -> int:
        return sum(hi - lo for i, (lo, hi) in enumerate(self.batches) if i in self.committed)

    def notify(self) -> None:
        if self.progress:
            self.progress(self.asset, self.poses_done, len(self.poses), dict(self.worker_poses))

    def commit(self, index: int, result: BatchResult, worker: str = "", finish: bool = True) -> bool:
        """Write batch ``index`` as its shard; False (and nothing written) if it is already in.
        With ``finish`` (the default), the last batch's commit also assembles the file
        (:meth:`finish`); the local executor commits on a thread and finishes in its own.

        A second result for a committed batch (a task run twice after a worker loss) is
        identical by construction, so it is dropped rather than written again.
        """
        if index in self.committed:
            return False
        lo, hi = self.batches[index]
        for name in bakefile.SHARD_FIELDS:
            rows = len(getattr(result, name))
            if rows != hi - lo:
                raise SwishbenchError(f"{self.asset}: batch {index} came back with {rows} poses in '{name}', "
                                      f"expected {hi - lo} (poses {lo}..{hi - 1})")
        t_write = time.perf_counter()
        bakefile.write_shard(self.parts, index, result)
        self.committed.add(index)
        if self.assembly is not None:
            self._feed_assembly(index, result)
        self.timing["write_s"] += time.perf_counter() - t_write
        self.baked += hi - lo
        if worker:
            self.worker_poses[worker] = self.worker_poses.get(worker, 0) + hi - lo
        self.notify()
        if finish and not self.missing:
            self.finish()
        return True

    def open_assembly(self) -> None:
        """Write the final file as batches commit (in batch order: the batches committed
        before are read back from their shards when their turn comes)."""
        self.assembly, self.assembled = bakefile.Assembler(self.final, self.setup, len(self.poses)), 0

    def abort_assembly(self) -> None:
        if self.assembly is not None:
            self.assembly.abort()
            self.assembly = None

    def _feed_assembly(self, index: int, result: BatchResult) -> None:
        while self.assembled < len(self.batches) and self.assembled in self.committed:
            i = self.assembled
            shard = result if i == index else bakefile.read_shard(bakefile.shard_path(self.parts, i))
            if shard is None:
                raise ExecutorError(f"{bakefile.shard_path(self.parts, i)}: committed batch unreadable while "
                                    f"writing {self.final}")
            self.assembly.write(*self.batches[i], shard)
            self.assembled += 1
        self.assembly.sync()

    def bake_dynamic(self) -> dict | None:
        """The dynamic animations ([dynamics]) chunk by chunk, each committed as its shard
        (a resumed bake bakes only the missing chunks), on a solver built here; the /dynamic
        group's description for :func:`bakefile.assemble`, or None where none are asked for."""
        from swishbench.pipeline.bake.dynamic import dynamic_poses, run_trajectories, trajectory_offsets

        d = self.cfg.dynamics
        if d.animations == 0:
            return None
        angles, split = dynamic_poses(self.cfg, self.setup.limits)
        chunks = batch_ranges(len(angles), self.cfg.bake.batch)
        missing = [i for i in range(len(chunks))
                   if bakefile.read_dynamic_shard(bakefile.dynamic_shard_path(self.parts, i)) is None]
        if missing:
            b = self.cfg.bake
            solver = build_solver(self.setup, b.backend, b.device, b.precision)
            frames = angles.shape[1]
            label = f"{self.asset} dynamic animations"  # the bar counts their frames, a pose each
            done = sum(hi - lo for i, (lo, hi) in enumerate(chunks) if i not in missing) * frames
            for index in missing:
                lo, hi = chunks[index]
                t_sim = time.perf_counter()
                tick = (lambda f, _t, lo=lo, hi=hi, base=done: self.progress(
                    label, base + (hi - lo) * f, len(angles) * frames, {})) if self.progress else None
                x = run_trajectories(self.setup, solver, angles[lo:hi], progress=tick)
                done += (hi - lo) * frames
                self.timing["solver_s"] += time.perf_counter() - t_sim
                finite = np.isfinite(x).all(axis=(1, 2, 3))
                x = np.where(finite[:, None, None, None], x, self.setup.sim.rest)  # flagged below
                offsets = trajectory_offsets(self.setup, angles[lo:hi], x)
                bakefile.write_dynamic_shard(self.parts, index, {
                    "angles": angles[lo:hi].astype(np.float32),
                    "rotations": angles_to_quats(angles[lo:hi]).astype(np.float32),
                    "offsets": offsets.astype(np.float32),
                    "flags": np.where(finite, 0, FLAG_NOT_FINITE).astype(np.uint8)})
        return {"split": split, "batches": chunks, "fps": self.cfg.solver.fps, "seconds": d.seconds, "hz": d.hz}

    def finish(self) -> BakeReport:
        """Bake the dynamic animations (if any), assemble the shards into the final file and
        report (all batches must be in)."""
        t_finish = time.perf_counter()
        dynamic = self.bake_dynamic()
        t_assemble = time.perf_counter()
        backend = self.cfg.bake.backend
        version = self.backend_version or probe(backend).version
        attrs = bakefile.file_attrs(self.setup, self.identity_json, self.asset_hash, self.backend_label, version)
        if self.assembly is not None and self.assembled == len(self.batches):
            try:
                self.assembly.close(self.setup, self.poses, attrs, self.parts, dynamic)
            except BaseException:
                self.abort_assembly()
                raise
            self.assembly = None
        else:
            self.abort_assembly()
            bakefile.assemble(self.final, self.setup, self.poses, self.batches, self.parts, attrs, dynamic)
        shutil.rmtree(self.parts)
        report = _report_from_file(self.final, self.backend_label)
        self.timing["write_s"] += time.perf_counter() - t_assemble
        self.timing["finish_s"] = time.perf_counter() - t_finish
        report.wall_s = time.perf_counter() - self.t0
        report.baked_poses = self.baked
        for name in ("solver_s", "targets_s", "write_s", "commit_wait_s", "finish_s", "setup_s", "load_s"):
            if name in self.timing:
                setattr(report, name, self.timing[name])
        report.solver_split = {k: self.timing[k] for k in PROTOCOL_CLOCK if k in self.timing}
        report.executor, report.worker_poses = self.executor, dict(self.worker_poses)
        self.report = report
        return report


def prepare_job(cfg: Config, asset: str, out_dir: Path, resume: bool = False, force: bool = False,
                progress: Progress | None = None, executor: str = "local",
                before_setup: Callable[[], None] | None = None) -> BakeJob | BakeReport:
    """The job of baking ``asset``, or the report of its complete file when it is cached
    (``before_setup`` is called once the asset is known to need baking, before its setup)."""
    backend, device = cfg.bake.backend, cfg.bake.device
    asset_hash, identity_json = asset_identity(cfg, asset)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = bake_path(out_dir, asset)
    parts = final.with_name(final.name + ".parts")
    t0 = time.perf_counter()
    if final.exists() and not force:
        cached = _cached_report(final, asset_hash, cfg.bake.solver_label)
        if cached is not None:
            return cached
        raise SwishbenchError(f"{final}: exists from another configuration; use --force to bake it again")
    if force and parts.exists():
        shutil.rmtree(parts)
    if before_setup is not None:
        before_setup()

    setup = AssetSetup.build(cfg, asset)
    poses = sample_poses(cfg.poses, setup.limits)
    batches = batch_ranges(len(poses), cfg.bake.batch)
    manifest = {"asset": asset, "asset_hash": asset_hash, "batches": [list(b) for b in batches]}
    _check_manifest(parts, manifest, resume)
    parts.mkdir(exist_ok=True)
    (parts / "manifest.json").write_text(json.dumps(manifest))
    committed = {i for i in range(len(batches)) if bakefile.read_shard(bakefile.shard_path(parts, i)) is not None}
    job = BakeJob(cfg=cfg, asset=asset, asset_hash=asset_hash, identity_json=identity_json, setup=setup,
                  poses=poses, batches=batches, final=final, parts=parts, committed=committed, t0=t0,
                  progress=progress, executor=executor)
    job.timing["setup_s"] = time.perf_counter() - t0
    return job


class LocalExecutor:
    """Bakes in this process: the solver of the spec's backend, targets on a thread pool."""

    name = "local"
    concurrent_assets = False  # one asset after the other: each asset's wall time is its own

    def __init__(self):
        self._solver_loaded = {}  # (backend, device, precision) -> the future of its prepare_cloth_solver

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @staticmethod
    def _solver_key(cfg: Config) -> tuple[str, str, str]:
        return cfg.bake.backend, cfg.bake.device, cfg.bake.precision

    def prepare_solver(self, cfg: Config) -> None:
        """Start loading the solver's framework and kernels (once a solver) on a thread of its
        own, so that it overlaps the asset's setup (warp on CUDA: the context and the solver
        module). A job that is never baked (every batch already committed, or a setup that
        failed) leaves its load unawaited: it only warms a cache."""
        key = self._solver_key(cfg)
        if key not in self._solver_loaded:
            loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="solver-load")
            self._solver_loaded[key] = loader.submit(get_backend(key[0]).prepare_cloth_solver, key[1], key[2])
            loader.shutdown(wait=False)  # its one task runs on; the thread ends with it

    def bake(self, jobs: list[BakeJob]) -> None:
        for job in jobs:
            self._bake_job(job)

    def _bake_job(self, job: BakeJob) -> None:
        setup, angles = job.setup, job.poses.angles
        t_load = time.perf_counter()
        loading = self._solver_loaded.get(self._solver_key(job.cfg))
        if loading is not None:
            loading.result()  # its error (e.g. no such device) is raised here
        solver = build_solver(setup, job.cfg.bake.backend, job.cfg.bake.device, job.cfg.bake.precision)
        job.timing["load_s"] = time.perf_counter() - t_load
        # While the solver simulates batch i+1, the targets of batch i (offsets, normal maps,
        # checks) run on a thread pool (numpy, FFTW and h5py release the GIL) and one commit
        # thread waits for them and writes the shard, so the solver waits for neither. At
        # most one commit is outstanding: the host holds two batches' results at most.
        committing = None  # the commit thread's future for the previous batch

        def commit_batch(index, futures):  # on the commit thread: its own timing keys only
            result, seconds = gather_targets(futures)
            job.timing["targets_s"] += seconds
            job.commit(index, result, finish=False)

        def wait_commit():
            t_wait = time.perf_counter()
            committing.result()  # re-raises the commit's error here, in the solver's thread
            job.timing["commit_wait_s"] += time.perf_counter() - t_wait

        job.timing.setdefault("commit_wait_s", 0.0)
        job.open_assembly()
        try:
            with ThreadPoolExecutor(max_workers=target_workers(), thread_name_prefix="targets") as pool, \
                    ThreadPoolExecutor(max_workers=1, thread_name_prefix="commit") as writer:
                for index in job.missing:
                    lo, hi = job.batches[index]
                    t_sim = time.perf_counter()
                    x, v = run_protocol(setup, solver, angles[lo:hi], clock=job.timing)
                    job.timing["solver_s"] += time.perf_counter() - t_sim
                    futures = submit_targets(pool, setup, angles[lo:hi], x, v)
                    if committing is not None:
                        wait_commit()
                    committing = writer.submit(commit_batch, index, futures)
                if committing is not None:
                    wait_commit()
            if not job.missing:
                job.finish()
        except BaseException:
            job.abort_assembly()  # the shards stay: --resume continues from them
            raise


def bake_assets(cfg: Config, assets: list[str], out_dir: Path, backend: str | None = None, resume: bool = False,
                force: bool = False, progress: Progress | None = None, executor=None) -> list[BakeReport]:
    """Bake several assets of one config (see ``bake_asset``); one report per asset, in order.

    An executor with ``concurrent_assets`` (dask) gets every asset's missing batches at once,
    so the cluster bakes the assets together; ``executor`` must be entered (``with``).
    """
    if backend and backend != cfg.bake.backend:
        cfg = cfg.model_copy(update={"bake": cfg.bake.model_copy(update={"backend": backend})})
    executor = executor or LocalExecutor()
    groups = [list(assets)] if executor.concurrent_assets else [[a] for a in assets]
    prepare_solver = getattr(executor, "prepare_solver", None)  # an executor that solves in this process
    reports = {}
    for group in groups:
        jobs = []
        for asset in group:
            item = prepare_job(cfg, asset, out_dir, resume, force, progress, executor.name,
                               partial(prepare_solver, cfg) if prepare_solver else None)
            if isinstance(item, BakeReport):
                reports[asset] = item
                continue
            item.notify()
            if item.missing:
                jobs.append(item)
            else:  # every batch was committed by an interrupted bake
                reports[asset] = item.finish()
        executor.bake(jobs)
        for job in jobs:
            if job.report is None:  # an executor must commit every batch; never leave one out silently
                raise ExecutorError(f"{job.asset}: batches {job.missing} were not baked by the "
                                    f"{executor.name} executor")
            reports[job.asset] = job.report
    return [reports[a] for a in assets]


def bake_asset(cfg: Config, asset: str, out_dir: Path, backend: str | None = None, resume: bool = False,
               force: bool = False, progress=None, executor=None) -> BakeReport:
    """Bake one asset into ``out_dir/<asset>.h5``; returns the report.

    An existing complete file of the same asset hash is reused (``cached``) unless
    ``force``. ``progress(done, total)`` is called after every committed batch (by the
    local executor, from its commit thread).
    """
    tick = (lambda _asset, done, total, _workers: progress(done, total)) if progress else None
    return bake_assets(cfg, [asset], out_dir, backend, resume, force, tick, executor)[0]


def _cached_report(final: Path, asset_hash: str, backend: str) -> BakeReport | None:
    with bakefile.open_bake(final) as f:
        if f.attrs.get("asset_hash") != asset_hash:
            return None
    report = _report_from_file(final, backend)
    report.cached = True
    return report


def _report_from_file(path: Path, backend: str) -> BakeReport:
    with bakefile.open_bake(path) as f:
        flags = f["sim/flags"][()]
        residual = f["sim/residual"][()]
        pen = f["sim/penetration"][()]
        solver = json.loads(f.attrs["solver_json"])
        protocol = json.loads(f.attrs["protocol_json"])
        return BakeReport(
            asset=str(f.attrs["asset"]), path=path, backend=backend, poses=len(flags),
            sim_vertices=int(f["sim/rest"].shape[0]), game_vertices=int(f["game/rest"].shape[0]),
            substeps_per_pose=solver["substeps"] * (protocol["transition_frames"] + protocol["settle_frames"]),
            wall_s=0.0, baked_poses=0,
            flagged={
                "not_settled": int(np.count_nonzero(flags & FLAG_NOT_SETTLED)),
                "penetrating": int(np.count_nonzero(flags & FLAG_PENETRATING)),
                "not_finite": int(np.count_nonzero(flags & FLAG_NOT_FINITE)),
                "any": int(np.count_nonzero(flags)),
            },
            max_penetration_m=float(np.max(pen)) if len(pen) else 0.0,
            max_residual_mps=float(np.max(residual)) if len(residual) else 0.0,
            dynamic_shape=tuple(int(n) for n in f["dynamic/angles"].shape[:2]) if "dynamic" in f else (),
            dynamic_flagged=int(np.count_nonzero(f["dynamic/flags"][()])) if "dynamic" in f else 0,
        )
