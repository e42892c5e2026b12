"""Scene specs: who is on the field, what each player needs, and where each stage runs.

A scene TOML names the bake/learn config its assets come from, groups of players (an
asset, a feature set, how many, which poses they play), the runtime settings (precision,
K, database size, temporal-filter decay, drama factor, texture size and output format),
the backends to compare (each a placement of the four stages), and how to measure. It
is validated on load like the bake configs: an unknown key, a wrong type or an
out-of-range value names the file, the key and what is allowed, before any work.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from swishbench.backends.base import DTYPES, RUNTIME_STAGES
from swishbench.config import (
    ASSETS,
    SCENES,
    Config,
    Strict,
    _format_validation,
    _read_toml,
    load_config,
    missing_spec,
    presets_dir,
    resolve_spec,
    shipped,
)
from swishbench.errors import ConfigError

# What each feature set needs (the paper's "full effect, mesh only, normals only").
FEATURES = ("full", "mesh_only", "normals_only")
NEEDS_MESH = {"full": True, "mesh_only": True, "normals_only": False}
NEEDS_NORMALS = {"full": True, "mesh_only": False, "normals_only": True}
# Bytes per texel of the per-player normal output, by format. "native": two channels in
# the runtime precision, which is what the backends write.
TEXTURE_FORMATS = {"native": None, "bc5": 1, "rg8": 2, "rgb8": 3, "rgba8": 4, "rg16f": 4, "rg32f": 8}
DEFAULT_SCENE = "default_scene.toml"


class PlayerGroup(Strict):
    """Players that share an asset, a feature set and a pose source."""

    asset: str
    features: Literal["full", "mesh_only", "normals_only"] = "full"
    count: int | None = Field(None, ge=1, le=100000, description="how many players (or give names)")
    names: list[str] | None = Field(None, min_length=1, description="explicit players, one per name")
    poses: Literal["test", "animation"] = Field("test", description="test split of the bake, or a procedural animation")
    drama: float | None = Field(None, ge=0.0, le=10.0, description="drama factor (default: runtime.drama)")
    dynamics: bool = Field(False, description="run the dynamics stage (learned secondary motion) for these players; "
                                              "their asset's model must have one")

    @model_validator(mode="after")
    def _count_or_names(self):
        if (self.count is None) == (self.names is None):
            raise ValueError("a player group needs exactly one of 'count' or 'names'")
        if self.dynamics and self.features == "normals_only":
            raise ValueError("dynamics = true needs the mesh: a normals_only group has none (use full or mesh_only)")
        return self

    @property
    def size(self) -> int:
        return self.count if self.count is not None else len(self.names)


class TextureSpec(Strict):
    width: int | None = Field(None, ge=8, le=4096, description="normal-map texels around (default: the bake config's)")
    height: int | None = Field(None, ge=8, le=4096, description="normal-map texels along the height")
    format: Literal["native", "bc5", "rg8", "rgb8", "rgba8", "rg16f", "rg32f"] = Field(
        "native", description="per-player output format of the memory model; native = 2 channels of the precision")


class RuntimeSpec(Strict):
    precision: Literal["float64", "float32", "float16", "bfloat16"] = "float32"
    components: int | None = Field(None, ge=1, le=4096, description="PCA basis size K (default: the config's)")
    database_size: int | None = Field(None, ge=1, le=65536, description="normal maps in the database")
    vq_block: int | None = Field(None, ge=1, le=64, description="VQ block edge [texels]")
    vq_codebook: int | None = Field(None, ge=2, le=65536, description="VQ codebook entries per asset")
    hidden: list[Annotated[int, Field(ge=1, le=8192)]] | None = Field(
        None, min_length=1, max_length=16, description="SwishNet hidden widths (default: the config's)")
    decay: float = Field(0.25, ge=0.0, lt=1.0, description="temporal filter: weight of the previous frame's texture")
    drama: float = Field(1.0, ge=0.0, le=10.0, description="drama factor: bone deviations are scaled by it")
    textures: TextureSpec = TextureSpec()


class BackendSpec(Strict):
    """One column of the report: a placement of the four stages, with a precision."""

    label: str | None = Field(None, description="the column's name (--backends takes a comma-separated list of "
                                                 "them, so no comma)")
    placement: str | dict[str, str] = Field(description="'backend:device' for all stages, or a table stage -> "
                                                        "'backend:device' (key 'rest' = the stages not named)")
    precision: str | dict[str, str] | None = Field(None, description="dtype, or per 'backend:device'")
    options: dict[str, dict] = Field({}, description="runtime options per backend name")
    overlap: bool = Field(False, description="Swish's pipelining: the device frame N runs under the host inference "
                                             "of frame N+1 (outputs one frame late); needs inference alone on a CPU "
                                             "placement")

    @field_validator("label")
    @classmethod
    def _selectable(cls, v):
        if v is not None and ("," in v or not v.strip()):
            raise ValueError(f"label {v!r}: a label names a column for --backends (a comma-separated list), so it "
                             "must be non-empty and have no comma")
        return v

    @field_validator("placement")
    @classmethod
    def _stages(cls, v):
        if isinstance(v, dict):
            bad = [k for k in v if k not in (*RUNTIME_STAGES, "rest")]
            if bad:
                raise ValueError(f"unknown stage(s) {', '.join(bad)}; stages: {', '.join(RUNTIME_STAGES)}, rest")
        return v

    def stage_placement(self) -> dict[str, str]:
        if isinstance(self.placement, str):
            return {s: self.placement for s in RUNTIME_STAGES}
        rest = self.placement.get("rest")
        out = {s: self.placement.get(s, rest) for s in RUNTIME_STAGES}
        missing = [s for s, p in out.items() if p is None]
        if missing:
            raise ConfigError(f"backend '{self.name}': no placement for stage(s) {', '.join(missing)} (add 'rest')")
        return out

    @property
    def name(self) -> str:
        if self.label:
            return self.label
        places = dict.fromkeys(self.stage_placement().values())
        return "+".join(places)


class MeasureSpec(Strict):
    warmup: int = Field(3, ge=1, le=1000, description="frames run before timing (compile, caches); never timed")
    rounds: int = Field(3, ge=1, le=100, description="interleaved rounds over the backends")
    min_time_s: float = Field(0.05, gt=0.0, le=60.0, description="per stage and round: repetitions are calibrated "
                                                                "to fill at least this")
    min_reps: int = Field(5, ge=1, le=100000)
    max_reps: int = Field(200, ge=1, le=1000000)
    pose_frames: int = Field(8, ge=1, le=1024, description="distinct input poses rotated between repetitions")
    accuracy: bool = Field(True, description="measure accuracy against the baked ground truth")
    cold_cache: bool = Field(False, description="also take cold-cache samples: each after a cache flush (GPU: "
                                                "4x the L2, as triton's do_bench; CPU: 8 MiB, past L1/L2)")


class SceneInfo(Strict):
    name: str = "scene"
    description: str = ""
    assets_config: str = Field("quick.toml", description="bake/learn config of the assets (file or shipped name)")
    artifacts: str | None = Field(None, description="directory of cached bakes and models "
                                                    "(default: $SWISHBENCH_CACHE or ~/.cache/swishbench)")


class Scene(Strict):
    scene: SceneInfo = SceneInfo()
    players: list[PlayerGroup] = Field(min_length=1)
    runtime: RuntimeSpec = RuntimeSpec()
    backends: list[BackendSpec] | Literal["auto"] = "auto"
    measure: MeasureSpec = MeasureSpec()
    sweep: dict | None = Field(None, description="axes of `swishbench sweep` (see swishbench.harness.scene.sweep_spec)")

    @property
    def total_players(self) -> int:
        return sum(g.size for g in self.players)

    def assets(self) -> list[str]:
        """The assets the players use, in first-use order: the only ones baked, trained, loaded."""
        return list(dict.fromkeys(g.asset for g in self.players))

    def groups_of(self, asset: str) -> list[PlayerGroup]:
        return [g for g in self.players if g.asset == asset]

    def with_players(self, total: int) -> "Scene":
        """The same scene with ``total`` players, spread over the groups in proportion
        (largest remainder); groups that get none are dropped (at least one stays)."""
        sizes = [g.size for g in self.players]
        n = sum(sizes)
        exact = [total * s / n for s in sizes]
        counts = [int(e) for e in exact]
        for i in sorted(range(len(sizes)), key=lambda i: exact[i] - counts[i], reverse=True)[: total - sum(counts)]:
            counts[i] += 1
        groups = [g.model_copy(update={"count": c, "names": None}) for g, c in zip(self.players, counts) if c > 0]
        return self.model_copy(update={"players": groups})


# ----------------------------------------------------------------------------- loading
def resolve_path(path: str | Path) -> Path:
    """A scene path, or the name of a shipped scene (``madden21.toml``, in
    ``bench_configs/scenes/``); a path from before the split of ``bench_configs/`` into
    folders loads with a warning (:func:`swishbench.config.resolve_spec`). A path that is
    neither comes back as given."""
    return resolve_spec(path, SCENES)


def load_scene(path: str | Path | None = None) -> tuple[Scene, Path]:
    """Read and validate a scene (the embedded default when ``path`` is None)."""
    path = resolve_path(path or DEFAULT_SCENE)
    if not path.exists():
        raise missing_spec(path, SCENES)
    scene = parse_scene(_read_toml(path, "scene"), path)
    return scene, path


def parse_scene(data: dict, source: str | Path = "<scene>") -> Scene:
    try:
        scene = Scene.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_validation(Path(source), e, Scene)) from None
    for i, b in enumerate(scene.backends if scene.backends != "auto" else []):
        for stage, where in b.stage_placement().items():
            if where.count(":") != 1:
                raise ConfigError(f"{source}: key 'backends.{i}.placement' ({stage}): '{where}' must be "
                                  "'backend:device', e.g. 'numba:cpu' or 'warp:cuda'")
        placed = b.stage_placement()
        shared = [s for s in RUNTIME_STAGES if s != "inference" and placed[s] == placed["inference"]]
        if b.overlap and (shared or not placed["inference"].endswith(":cpu")):
            raise ConfigError(f"{source}: key 'backends.{i}.overlap': overlap needs inference alone on a CPU placement "
                              f"(here inference = '{placed['inference']}'"
                              f"{', shared with ' + ', '.join(shared) if shared else ''}); e.g. placement = "
                              "{ inference = 'numba:cpu', rest = 'warp:cuda' }")
        precisions = [b.precision] if isinstance(b.precision, str) else list((b.precision or {}).values())
        bad = [p for p in precisions if p not in DTYPES]
        if bad:
            raise ConfigError(f"{source}: key 'backends.{i}.precision': unknown precision {bad[0]!r}; "
                              f"allowed: {', '.join(DTYPES)}")
    from swishbench.harness.scene.sweep_spec import parse_table

    parse_table(scene.sweep, source)  # an unknown axis or value fails on load, before any work
    return scene


def assets_config_path(scene: Scene, scene_path: Path) -> Path:
    """The file of the scene's ``assets_config``: beside the scene; for a scene in
    ``bench_configs/scenes/`` (a checkout's, a gate's base worktree's, a wheel's), in that
    tree's ``bench_configs/assets/``, as it was beside the scene before the split into
    folders (both sides of a gate read the asset config of the scene they are given); else
    a path or a shipped config's name (:func:`swishbench.config.resolve_spec`)."""
    name = scene.scene.assets_config
    here = scene_path.parent
    shipped_tree = here.name == SCENES and here.parent.name == "bench_configs"
    candidates = [here / name] + ([here.parent / ASSETS / name] if shipped_tree else [])
    found = next((c for c in candidates if c.exists()), None) or resolve_spec(name, ASSETS)
    if not found.exists():
        raise ConfigError(f"{scene_path}: key 'scene.assets_config': no config file {name!r} beside the scene "
                          f"({here}), from {Path.cwd()}, nor shipped; the shipped configs in {presets_dir() / ASSETS} "
                          f"are {', '.join(shipped(ASSETS))}")
    return found


def assets_config(scene: Scene, scene_path: Path) -> Config:
    """The bake/learn config of the scene's assets, with the scene's overrides applied
    (texture size; K, database size, VQ) and only the assets its players use."""
    cfg = load_config(assets_config_path(scene, scene_path))
    missing = [a for a in scene.assets() if a not in cfg.assets]
    if missing:
        raise ConfigError(f"{scene_path}: key 'players.asset': unknown asset '{missing[0]}'; "
                          f"known assets: {', '.join(sorted(cfg.assets))}")
    rt, tex = scene.runtime, scene.runtime.textures
    learn = {k: v for k, v in {"components": rt.components, "database_size": rt.database_size, "hidden": rt.hidden,
                               "vq_block": rt.vq_block, "vq_codebook": rt.vq_codebook}.items() if v is not None}
    maps = {k: v for k, v in {"width": tex.width, "height": tex.height}.items() if v is not None}
    return cfg.model_copy(update={
        "bake": cfg.bake.model_copy(update={"assets": scene.assets()}),
        "learn": cfg.learn.model_copy(update=learn),
        "normal_map": cfg.normal_map.model_copy(update=maps),
    })


__all__ = ["Scene", "PlayerGroup", "BackendSpec", "load_scene", "parse_scene", "resolve_path", "assets_config",
           "assets_config_path", "FEATURES", "TEXTURE_FORMATS", "NEEDS_MESH", "NEEDS_NORMALS"]
