"""Bakes and models a scene needs: only its players' assets, cached by what made them.

Each asset's bake lives in ``<root>/<asset>-<asset hash>/`` (the hash covers everything
that determines the bake's bytes), and its model beside it as
``<asset>.model-<learn hash>.h5`` (the learning settings; the model's metadata also
records the bake's sha256). A second run finds both and re-bakes, re-trains nothing.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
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

    def as_dict(self) -> dict:
        """Where the artifacts are and what they are: their sha256 (a path alone does not
        say which bytes a figure came from)."""
        return {"asset": self.asset, "bake": str(self.bake), "model": str(self.model),
                "bake_sha256": _sha256(self.bake), "model_sha256": _sha256(self.model),
                "bake_cached": self.bake_cached, "model_cached": self.model_cached}


def _sha256(path: Path) -> str | None:
    from swishbench.pipeline.learn.model import file_sha256

    return file_sha256(path) if Path(path).is_file() else None


def default_root() -> Path:
    return Path(os.environ.get("SWISHBENCH_CACHE") or Path.home() / ".cache" / "swishbench")


def learn_hash(cfg: Config) -> str:
    from swishbench.pipeline.learn.model import learn_json

    return hashlib.sha256(learn_json(cfg).encode()).hexdigest()[:12]


def locate(cfg: Config, asset: str, root: Path) -> AssetArtifacts:
    """Where the asset's artifacts are, and whether they already exist (nothing is built)."""
    from swishbench.pipeline.bake.bakefile import open_bake
    from swishbench.pipeline.learn.model import cached_model

    asset_hash, _ = asset_identity(cfg, asset)
    directory = Path(root) / f"{asset}-{asset_hash}"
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


def ensure(cfg: Config, asset: str, root: Path, bake_progress=None, train_progress=None) -> AssetArtifacts:
    """Bake and train ``asset`` unless cached; returns where its artifacts are. A cached
    asset needs only its two files: the bake and learn phases are imported only to build."""
    found = locate(cfg, asset, root)
    if found.model_cached:
        return found
    from swishbench.pipeline.bake.job import bake_asset
    from swishbench.pipeline.learn.train import train_asset

    if not found.bake_cached:
        bake_asset(cfg, asset, found.directory, progress=bake_progress)
    train_asset(cfg, asset, found.directory, progress=train_progress, model_file=found.model)
    return found
