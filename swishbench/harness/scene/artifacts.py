"""Bakes and models a scene needs: only its players' assets, cached by what made them.

Each asset's bake lives in ``<root>/<asset>-<asset hash>-<bake code hash>/`` (the asset
hash covers every setting that determines the bake's bytes, the code hash the source of
the bake phase: a commit that changes the solver gets a bake of its own), and its model
beside it as ``<asset>.model-<learn hash>.h5`` (the learning settings and the source of the
learn phase; the model's metadata also records the bake's sha256). A second run finds both
and re-bakes, re-trains nothing.

Two processes that need one asset at once (two CI jobs on one runner, a gate's two
workers) take turns: an asset is built under a file lock beside its directory, and the
second process waits, then finds it built. A bake left half done by a process that died
(its lock is gone with it) is resumed from its committed batches.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from swishbench.config import Config, asset_identity
from swishbench.pipeline.bake.bakefile import bake_path


@dataclass
class AssetArtifacts:
    asset: str
    directory: Path
    bake: Path
    model: Path
    bake_cached: bool
    model_cached: bool
    bake_s: float | None = None  # seconds this process spent baking / training (None: it did not)
    train_s: float | None = None

    def as_dict(self) -> dict:
        """Where the artifacts are and what they are: their sha256 (a path alone does not
        say which bytes a figure came from)."""
        return {"asset": self.asset, "bake": str(self.bake), "model": str(self.model),
                "bake_sha256": _sha256(self.bake), "model_sha256": _sha256(self.model),
                "bake_cached": self.bake_cached, "model_cached": self.model_cached,
                "bake_s": self.bake_s, "train_s": self.train_s}


def _sha256(path: Path) -> str | None:
    from swishbench.pipeline.learn.model import file_sha256

    return file_sha256(path) if Path(path).is_file() else None


def default_root() -> Path:
    return Path(os.environ.get("SWISHBENCH_CACHE") or Path.home() / ".cache" / "swishbench")


# The source of each phase (relative to the package), hashed into its artifact's name.
BAKE_CODE = ("pipeline/bake/*.py", "kernels/*_xpbd.py", "kernels/numba_kinematics.py", "kernels/numba_rotations.py",
             "kernels/numpy_mesh.py", "rig.py", "h5io.py", "config.py")
LEARN_CODE = ("pipeline/learn/*.py", "kernels/numpy_runtime.py", "kernels/numpy_mesh.py", "pipeline/bake/normalmap.py")
LOCK_WAIT_S = 3600.0  # how long a process waits for another that builds the same asset


@cache
def code_hash(patterns: tuple[str, ...]) -> str:
    """sha256 (12 hex digits) of the package's source files matching ``patterns``, by path."""
    package = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for path in sorted({p for pattern in patterns for p in package.glob(pattern)}):
        h.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def learn_hash(cfg: Config) -> str:
    from swishbench.pipeline.learn.model import learn_json

    return hashlib.sha256((learn_json(cfg) + code_hash(LEARN_CODE)).encode()).hexdigest()[:12]


def locate(cfg: Config, asset: str, root: Path) -> AssetArtifacts:
    """Where the asset's artifacts are, and whether they already exist (nothing is built)."""
    from swishbench.pipeline.bake.bakefile import open_bake
    from swishbench.pipeline.learn.model import cached_model

    asset_hash, _ = asset_identity(cfg, asset)
    directory = Path(root) / f"{asset}-{asset_hash}-{code_hash(BAKE_CODE)}"
    bake = bake_path(directory, asset)
    model = directory / f"{asset}.model-{learn_hash(cfg)}.h5"
    bake_cached = False
    if bake.exists():
        try:
            with open_bake(bake) as f:
                bake_cached = f.attrs.get("asset_hash") == asset_hash
        except Exception:  # an unreadable file is baked again (bake_asset reports it)
            bake_cached = False
    model_cached = bake_cached and cached_model(cfg, asset, bake, model)
    return AssetArtifacts(asset, directory, bake, model, bake_cached, model_cached)


def tube_vertices(cfg: Config) -> int:
    """In-game vertices of the built-in tube garment: its grid with the UV seam's column."""
    g = cfg.garment
    return (g.around + 1) * g.rings


def game_vertices(cfg: Config, found: AssetArtifacts) -> int:
    """In-game vertices of the asset's garment: what its cached bake holds, else what
    baking it will give (the tube's grid from the config, a user mesh as the bake loads it)."""
    if found.bake_cached:
        from swishbench.pipeline.bake.bakefile import open_bake

        with open_bake(found.bake) as f:
            return int(f["game/rest"].shape[0])
    if not cfg.garment.mesh:
        return tube_vertices(cfg)
    from swishbench.pipeline.bake.garment import load_user_mesh

    return len(load_user_mesh(cfg.garment.mesh).rest)


def ensure(cfg: Config, asset: str, root: Path, bake_progress=None, train_progress=None, note=None,
           dynamics_progress=None) -> AssetArtifacts:
    """Bake and train ``asset`` unless cached; returns where its artifacts are. A cached
    asset needs only its two files: the bake and learn phases are imported only to build.
    ``note``: where to say that this process waits for another (default: stderr);
    ``dynamics_progress(step, steps, loss)``: the dynamics model's training, where it has one."""
    found = locate(cfg, asset, root)
    if found.model_cached:
        return found
    from filelock import FileLock, Timeout

    found.directory.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(found.directory) + ".lock")
    try:
        lock.acquire(timeout=0.5)
    except Timeout:
        (note or _stderr)(f"{asset}: another process is building it ({lock.lock_file}); waiting for it")
        try:
            lock.acquire(timeout=LOCK_WAIT_S)
        except Timeout:
            from swishbench.errors import SwishbenchError

            raise SwishbenchError(f"{asset}: {lock.lock_file} was held for {LOCK_WAIT_S:g} s by another process; "
                                  "if no swishbench runs, delete that file") from None
    try:
        found = locate(cfg, asset, root)  # the other process may have built it meanwhile
        if found.model_cached:
            return found
        from swishbench.pipeline.bake.job import bake_asset
        from swishbench.pipeline.learn.train import train_asset

        t0 = time.perf_counter()
        if not found.bake_cached:
            # Under the lock, a half-done bake is a dead process's: resume its committed batches.
            bake_asset(cfg, asset, found.directory, progress=bake_progress, resume=True)
            found.bake_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        train_asset(cfg, asset, found.directory, progress=train_progress, model_file=found.model,
                    dynamics_progress=dynamics_progress)
        found.train_s = time.perf_counter() - t1
        return found
    finally:
        lock.release()


def _stderr(text: str) -> None:
    print(text, file=sys.stderr)
