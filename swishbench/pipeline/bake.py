"""Bake orchestration: poses -> batches -> solver -> committed shards -> one HDF5 per asset."""

from __future__ import annotations

import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swishbench.backends import get_backend
from swishbench.backends.registry import probe
from swishbench.config import Config, asset_identity
from swishbench.errors import SwishbenchError
from swishbench.pipeline import bakefile
from swishbench.pipeline.asset import AssetSetup
from swishbench.pipeline.poses import sample_poses
from swishbench.pipeline.simulate import FLAG_NOT_FINITE, FLAG_NOT_SETTLED, FLAG_PENETRATING, concat_results, run_protocol, targets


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
    solver_s: float = 0.0  # time in the transition protocol (solver steps + host kinematics)
    targets_s: float = 0.0  # offsets, normal maps, checks: the part not hidden behind the next solve
    write_s: float = 0.0  # shards and the final file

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


# Poses per targets task: small enough to spread a batch over the cores, large enough
# to amortise numpy's per-call cost. Results do not depend on it (each pose is independent).
TARGET_CHUNK = 16


def _target_workers() -> int:
    try:
        return max(1, min(16, len(os.sched_getaffinity(0))))
    except AttributeError:
        return max(1, min(16, os.cpu_count() or 1))


def batch_ranges(n: int, size: int) -> list[tuple[int, int]]:
    return batch_ranges_from(0, n, size)


def batch_ranges_from(lo: int, hi: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(a + size, hi)) for a in range(lo, hi, size)]


def bake_path(out_dir: Path, asset: str) -> Path:
    return Path(out_dir) / f"{asset}.h5"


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


def bake_asset(cfg: Config, asset: str, out_dir: Path, backend: str | None = None, resume: bool = False,
               force: bool = False, progress=None) -> BakeReport:
    """Bake one asset into ``out_dir/<asset>.h5``; returns the report.

    An existing complete file of the same asset hash is reused (``cached``) unless
    ``force``. ``progress(done, total)`` is called after every committed batch.
    """
    if backend and backend != cfg.bake.backend:
        cfg = cfg.model_copy(update={"bake": cfg.bake.model_copy(update={"backend": backend})})
    backend, device = cfg.bake.backend, cfg.bake.device
    asset_hash, identity_json = asset_identity(cfg, asset)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = bake_path(out_dir, asset)
    parts = final.with_name(final.name + ".parts")
    t0 = time.perf_counter()
    if final.exists() and not force:
        cached = _cached_report(final, asset_hash, f"{backend}:{device}")
        if cached is not None:
            return cached
        raise SwishbenchError(f"{final}: exists from another configuration; use --force to bake it again")
    if force and parts.exists():
        shutil.rmtree(parts)

    setup = AssetSetup.build(cfg, asset)
    poses = sample_poses(cfg.poses, setup.limits)
    batches = batch_ranges(len(poses), cfg.bake.batch)
    manifest = {"asset": asset, "asset_hash": asset_hash, "batches": [list(b) for b in batches]}
    _check_manifest(parts, manifest, resume)
    parts.mkdir(exist_ok=True)
    (parts / "manifest.json").write_text(json.dumps(manifest))

    engine = get_backend(backend)
    solver = engine.cloth_solver(setup.model, device)
    done = [bakefile.read_shard(bakefile.shard_path(parts, i)) is not None for i in range(len(batches))]
    poses_done = sum(hi - lo for (lo, hi), d in zip(batches, done) if d)
    baked = 0
    timing = {"solver_s": 0.0, "targets_s": 0.0, "write_s": 0.0}
    if progress:
        progress(poses_done, len(poses))
    # The targets (offsets, normal maps, checks) of batch i run on a thread pool (numpy and
    # FFTW release the GIL) while the solver simulates batch i+1; shards are committed in
    # batch order once their targets are done.
    pending = None  # (index, lo, hi, futures, t_submitted) of the batch whose targets run

    def commit_pending():
        nonlocal poses_done, baked
        index, lo, hi, futures, t_submit = pending
        t_wait = time.perf_counter()
        result = concat_results([f.result() for f in futures])
        t_write = time.perf_counter()
        timing["targets_s"] += t_write - t_wait  # the part not hidden behind the next solve
        bakefile.write_shard(parts, index, result)
        timing["write_s"] += time.perf_counter() - t_write
        poses_done += hi - lo
        baked += hi - lo
        if progress:
            progress(poses_done, len(poses))

    with ThreadPoolExecutor(max_workers=_target_workers(), thread_name_prefix="targets") as pool:
        for index, (lo, hi) in enumerate(batches):
            if done[index]:
                continue
            t_sim = time.perf_counter()
            x, v = run_protocol(setup, solver, poses.angles[lo:hi])
            timing["solver_s"] += time.perf_counter() - t_sim
            if pending is not None:
                commit_pending()
            futures = [pool.submit(targets, setup, poses.angles[a:b], x[a - lo:b - lo], v[a - lo:b - lo],
                                   cfg.normal_map.fft) for a, b in batch_ranges_from(lo, hi, TARGET_CHUNK)]
            pending = (index, lo, hi, futures, time.perf_counter())
        if pending is not None:
            commit_pending()

    t_assemble = time.perf_counter()
    attrs = bakefile.file_attrs(setup, identity_json, asset_hash, f"{backend}:{device}", probe(backend).version)
    bakefile.assemble(final, setup, poses, batches, parts, attrs)
    shutil.rmtree(parts)
    report = _report_from_file(final, f"{backend}:{device}")
    timing["write_s"] += time.perf_counter() - t_assemble
    report.wall_s = time.perf_counter() - t0
    report.baked_poses = baked
    report.solver_s, report.targets_s, report.write_s = timing["solver_s"], timing["targets_s"], timing["write_s"]
    return report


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
        )
