"""The bake's HDF5 file (one per asset): a public contract, documented in docs/reference/bake-file.md.

Batches are committed as they finish, each as an atomically renamed shard under
``<asset>.h5.parts/``; a killed bake keeps every committed batch and ``--resume`` bakes
only the others. When all batches are in, the shards are assembled, in pose order, into
``<asset>.h5`` (written to a temporary name, then renamed), so the file appears only
when complete and its bytes do not depend on interruptions or on batch arrival order:
object timestamps are off and every write is deterministic.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, fields
from pathlib import Path

import h5py
import numpy as np

from swishbench import __version__
from swishbench.errors import BakeFileError
from swishbench.h5io import commit, dataset, group, open_checked
from swishbench.rig import JointLimits

FORMAT = "swishbench.bake"
FORMAT_VERSION = 3  # 3: /dynamic (animations baked dynamically; present when [dynamics] asks for them)
READ_VERSIONS = (2, 3)  # 2: /poses/trajectory, /poses/frame, /rig/limits; split by trajectory
@dataclass
class BatchResult:
    rotations: np.ndarray  # (B, 4, 4) float32 quaternions
    positions: np.ndarray  # (B, Nsim, 3) float32 [m]
    residual: np.ndarray  # (B,) float32 [m/s]
    penetration: np.ndarray  # (B,) float32 [m]
    flags: np.ndarray  # (B,) uint8
    offsets: np.ndarray  # (B, N, 3) float32 [m]
    maps: np.ndarray  # (B, H, W, 2) float16


def concat_results(parts: list[BatchResult]) -> BatchResult:
    """One BatchResult of several consecutive ones (pose order kept)."""
    if len(parts) == 1:
        return parts[0]
    return BatchResult(**{f: np.concatenate([getattr(r, f) for r in parts]) for f in BatchResult.__dataclass_fields__})


SHARD_FIELDS = [f.name for f in fields(BatchResult)]
# Where each BatchResult field lives in the final file, with its unit.
LAYOUT = {
    "rotations": ("poses/rotations", "quaternion (w, x, y, z) per spine joint"),
    "positions": ("sim/positions", "m, world space"),
    "residual": ("sim/residual", "m/s"),
    "penetration": ("sim/penetration", "m"),
    "flags": ("sim/flags", "bit 1 not settled, bit 2 penetrating, bit 4 not finite; 0 = good"),
    "offsets": ("game/offsets", "m, rest frame"),
    "maps": ("normals/maps", "tangent-space normal X, Y in [-1, 1]"),
}


# ----------------------------------------------------------------------------- shards
def shard_path(parts: Path, index: int) -> Path:
    return parts / f"batch_{index:06d}.h5"


def _commit_fields(final: Path, fields: dict) -> None:
    """Write named arrays as one shard atomically: a temporary file, fsync, rename; marked
    complete last, so a reader never takes a torn shard for a whole one."""
    tmp = final.with_suffix(".tmp")
    with h5py.File(tmp, "w", track_order=False) as f:
        for name, data in fields.items():
            dataset(f, name, data=data)
        f.attrs["complete"] = True
    commit(tmp, final)


def _read_fields(path: Path, names) -> dict | None:
    """A committed shard's arrays by name, or None if it is unreadable or incomplete."""
    try:
        with h5py.File(path, "r") as f:
            if not f.attrs.get("complete", False):
                return None
            return {name: f[name][()] for name in names}
    except (OSError, KeyError):
        return None


def write_shard(parts: Path, index: int, result: BatchResult) -> None:
    """Commit one batch atomically."""
    _commit_fields(shard_path(parts, index), {name: getattr(result, name) for name in SHARD_FIELDS})


def read_shard(path: Path) -> BatchResult | None:
    """A committed shard, or None if it is unreadable (then it is baked again)."""
    fields = _read_fields(path, SHARD_FIELDS)
    return None if fields is None else BatchResult(**fields)


# ----------------------------------------------------------------------------- dynamic shards
# The /dynamic group's per-animation datasets, in a dynamic shard and in the final file,
# with their units (A animations, T frames).
DYNAMIC_LAYOUT = {
    "angles": ("(A, T, 4, 2) float32", "rad (twist, side) per spine joint, per frame"),
    "rotations": ("(A, T, 4, 4) float32", "quaternion (w, x, y, z) per spine joint, per frame"),
    "offsets": ("(A, T, N, 3) float32", "m, rest frame, per frame"),
    "flags": ("(A,) uint8", "bit 4: a frame not finite; 0 = good"),
}


def dynamic_shard_path(parts: Path, index: int) -> Path:
    return parts / f"dynamic_{index:06d}.h5"


def write_dynamic_shard(parts: Path, index: int, result: dict) -> None:
    """Commit one chunk of dynamic animations atomically (as :func:`write_shard`)."""
    _commit_fields(dynamic_shard_path(parts, index), {name: result[name] for name in DYNAMIC_LAYOUT})


def read_dynamic_shard(path: Path) -> dict | None:
    """A committed dynamic shard, or None if it is unreadable (then it is baked again)."""
    return _read_fields(path, DYNAMIC_LAYOUT)


def _write_dynamic(f: h5py.File, dynamic: dict, parts: Path, final: Path) -> None:
    """The /dynamic group from the dynamic shards (``dynamic``: split, batches, fps, seconds, hz)."""
    g = group(f, "dynamic")
    chunks = []
    for index in range(len(dynamic["batches"])):
        shard = read_dynamic_shard(dynamic_shard_path(parts, index))
        if shard is None:
            raise BakeFileError(f"{dynamic_shard_path(parts, index)}: dynamic animations missing while assembling "
                                f"{final}")
        chunks.append(shard)
    for name, (_, unit) in DYNAMIC_LAYOUT.items():
        data = np.concatenate([c[name] for c in chunks])
        dataset(g, name, data=data, unit=unit, chunk_rows=1 if data.ndim > 1 else 0)
    dataset(g, "split", data=np.asarray(dynamic["split"], dtype=np.uint8), unit="0 train, 1 test (whole animations)")
    g.attrs.update(fps=float(dynamic["fps"]), seconds=float(dynamic["seconds"]), hz=list(dynamic["hz"]),
                   protocol="frame 0 settled by the bake's protocol, then one solver frame a frame, the state carried")


# ----------------------------------------------------------------------------- final file
class Assembler:
    """The asset's bake file written batch by batch, in pose order, to a temporary name;
    :meth:`close` adds what every pose shares and renames it into place.

    :func:`assemble` runs it over the committed shards in one go; the local executor feeds
    it each batch as the batch is committed (rows in batch order, on its commit thread),
    so little is left to write when the last batch is in. Both make the same HDF5 calls
    in the same order, hence the same bytes.
    """

    def __init__(self, final: Path, setup, n_pose: int):
        self.final, self.n_pose = Path(final), n_pose
        self.tmp = self.final.with_name(self.final.name + ".tmp")
        nm = setup.config.normal_map
        shapes = {
            "rotations": ((n_pose, 4, 4), np.float32),
            "positions": ((n_pose, setup.model.n_particles, 3), np.float32),
            "residual": ((n_pose,), np.float32),
            "penetration": ((n_pose,), np.float32),
            "flags": ((n_pose,), np.uint8),
            "offsets": ((n_pose, len(setup.game.rest), 3), np.float32),
            "maps": ((n_pose, nm.height, nm.width, 2), np.float16),
        }
        # write() runs on a bake's commit thread; abort() may come from the solver's thread
        # (an interrupt): it waits for the write in progress, and later writes are refused.
        self._lock, self._aborted = threading.Lock(), False
        self.file = h5py.File(self.tmp, "w", track_order=False)
        for g in ("poses", "sim", "game", "normals", "colliders", "rig"):
            group(self.file, g)
        self.out = {}
        for name, (path, unit) in LAYOUT.items():
            shape, dtype = shapes[name]
            self.out[name] = dataset(self.file, path, shape=shape, dtype=dtype, chunk_rows=min(16, n_pose), unit=unit)

    def write(self, lo: int, hi: int, result: BatchResult) -> None:
        """Poses lo..hi-1 (the caller writes batches in pose order)."""
        with self._lock:
            if self._aborted:
                raise BakeFileError(f"{self.tmp}: the bake was stopped; its shards are kept for --resume")
            for name in SHARD_FIELDS:
                self.out[name][lo:hi] = getattr(result, name)

    def sync(self) -> None:
        """Push the rows written so far to the disk (the raw pages only: HDF5's own state
        is untouched, so the bytes do not depend on when this runs), so :meth:`close` has
        little left to make durable."""
        with self._lock:
            if not self._aborted:
                os.fsync(self.file.id.get_vfd_handle())

    def close(self, setup, poses, attrs: dict, parts: Path, dynamic: dict | None = None) -> None:
        """What every pose shares (poses, rig, meshes, colliders), the /dynamic group from
        its shards (``dynamic``: split, batches, fps, seconds, hz), the attributes; then
        the file is made durable and renamed into place."""
        f = self.file
        dataset(f["poses"], "split", data=poses.split, unit="0 train, 1 test")
        dataset(f["poses"], "source", data=poses.source, unit="0 animation, 1 sobol, 2 file")
        dataset(f["poses"], "angles", data=poses.angles.astype(np.float32), unit="rad (twist, side) per spine joint")
        dataset(f["poses"], "trajectory", data=poses.trajectory.astype(np.int32),
                unit="trajectory id: an animation's frames share one; test/train split by it")
        dataset(f["poses"], "frame", data=poses.frame.astype(np.int32), unit="frame within the trajectory")
        dataset(f["rig"], "limits", data=setup.limits.bounds.astype(np.float64),
                unit="rad, spine joint x (twist, side) x (min, max)")
        dataset(f["game"], "rest", data=setup.game.rest.astype(np.float32), unit="m")
        dataset(f["game"], "faces", data=setup.game.faces.astype(np.int32))
        dataset(f["game"], "uv", data=setup.game.uv.astype(np.float32))
        dataset(f["game"], "sim_index", data=setup.sim.game_to_sim.astype(np.int32))
        dataset(f["game"], "skin_weights", data=setup.game_weights.astype(np.float32), unit="pelvis, spine_0..3")
        dataset(f["sim"], "rest", data=setup.sim.rest.astype(np.float32), unit="m")
        dataset(f["sim"], "faces", data=setup.sim.faces.astype(np.int32))
        dataset(f["sim"], "pinned", data=setup.sim.pinned.astype(np.uint8))
        dataset(f["colliders"], "capsules", data=setup.colliders.capsules, unit="m, rest end points")
        dataset(f["colliders"], "capsule_radii", data=setup.colliders.radii, unit="m")
        dataset(f["colliders"], "box_centers", data=setup.colliders.box_centers, unit="m, rest")
        dataset(f["colliders"], "box_half_extents", data=setup.colliders.box_half, unit="m")
        dataset(f["colliders"], "joint_heights", data=setup.skeleton.joint_heights, unit="m, pelvis, spine_0..3")
        if dynamic is not None:
            _write_dynamic(f, dynamic, parts, self.final)
        for key, value in attrs.items():
            f.attrs[key] = value
        f.close()
        commit(self.tmp, self.final)

    def abort(self) -> None:
        """Drop the partial file (a failed or interrupted bake resumes from its shards)."""
        with self._lock:
            self._aborted = True
            try:
                self.file.close()
            finally:
                self.tmp.unlink(missing_ok=True)


def assemble(final: Path, setup, poses, batches: list[tuple[int, int]], parts: Path, attrs: dict,
             dynamic: dict | None = None) -> None:
    """Write the asset's bake file from its shards, in pose order, then rename into place;
    ``dynamic`` (split, batches, fps, seconds, hz): the /dynamic group from its shards."""
    out = Assembler(final, setup, len(poses))
    try:
        for index, (lo, hi) in enumerate(batches):
            shard = read_shard(shard_path(parts, index))
            if shard is None:
                raise BakeFileError(f"{shard_path(parts, index)}: batch missing while assembling {final}")
            out.write(lo, hi, shard)
        out.close(setup, poses, attrs, parts, dynamic)
    except BaseException:
        out.abort()
        raise


def file_attrs(setup, config_json: str, asset_hash: str, backend: str, backend_version: str) -> dict:
    cfg = setup.config
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "swishbench_version": __version__,
        "asset": setup.name,
        "asset_hash": asset_hash,
        "config_json": config_json,
        "backend": backend,
        "backend_version": backend_version,
        "solver_json": json.dumps(cfg.solver.model_dump(mode="json"), sort_keys=True),
        "protocol_json": json.dumps(cfg.protocol.model_dump(mode="json"), sort_keys=True),
        "units": "lengths m, velocities m/s, angles rad, time s",
        "up_axis": "y",
        "timestamps": "none (deterministic bytes)",
    }


def read_rows(dataset: h5py.Dataset, rows: np.ndarray) -> np.ndarray:
    """The poses ``rows`` (increasing indices) of a per-pose dataset, reading only those."""
    if len(rows) == 0:
        return dataset[0:0]
    return dataset[np.asarray(rows)]


def bake_path(out_dir: Path, asset: str) -> Path:
    """Where the bake file of ``asset`` lives under ``out_dir``."""
    return Path(out_dir) / f"{asset}.h5"


def read_limits(path: str | Path) -> JointLimits:
    """The joint limits the bake sampled its poses in (``/rig/limits``, rad)."""
    with open_bake(path) as f:
        return JointLimits(np.asarray(f["rig/limits"][()], dtype=np.float64))


def open_bake(path: str | Path) -> h5py.File:
    """Open a bake file read-only, checking its format and version (2 or 3: a version 2
    file is a version 3 file without /dynamic)."""
    return open_checked(path, FORMAT, READ_VERSIONS, BakeFileError, "bake")
