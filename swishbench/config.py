"""Bake configuration: TOML files validated by pydantic models.

A bake config names the assets to bake (presets from ``bench_configs/assets/assets.toml`` or
assets defined in the config itself) and the settings of each phase. Every key has a
unit in its description. Unknown keys, wrong types and out-of-range values are rejected
with a message naming the file, the key and what is allowed.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import tomllib
import warnings
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from swishbench.errors import ConfigError, SwishbenchError

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Vec3 = tuple[float, float, float]
Range = tuple[float, float]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# ----------------------------------------------------------------------------- assets
class Capsule(Strict):
    """A capsule collider: segment a-b at rest [m], with an absolute ``radius`` or a
    ``thickness`` over the body (radius = the body's largest bone radius + thickness)."""

    a: Vec3
    b: Vec3
    radius: PositiveFloat | None = None
    thickness: PositiveFloat | None = None

    @model_validator(mode="after")
    def _one_radius(self):
        if (self.radius is None) == (self.thickness is None):
            raise ValueError("a capsule needs exactly one of 'radius' or 'thickness' [m]")
        return self


class Box(Strict):
    """A box collider, axis-aligned at rest [m].

    ``mount = "absolute"``: ``center`` is where the box is. ``"back"`` / ``"front"``: the
    box sits on the body's back (-z) / front (+z) at the height ``center[1]``; ``center[2]``
    is then the gap between the body surface and the box's inner face.
    """

    center: Vec3
    half_extents: tuple[PositiveFloat, PositiveFloat, PositiveFloat]
    mount: Literal["absolute", "back", "front"] = "absolute"


class Body(Strict):
    """A chain of capsules, one per bone (pelvis, spine_0..spine_3), radii [m]."""

    radii: tuple[PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat]


class Equipment(Strict):
    capsules: list[Capsule] = []
    boxes: list[Box] = []


class Asset(Strict):
    """A body plus equipment, by name (``[bodies.X]``, ``[equipment.Y]``) or inline."""

    body: str | Body
    equipment: list[str | Equipment] = []
    description: str = ""


# ----------------------------------------------------------------------------- phases
class RigConfig(Strict):
    joint_heights: tuple[float, float, float, float, float] = Field(
        (1.00, 1.08, 1.16, 1.24, 1.32), description="rest heights of pelvis, spine_0..3 [m]"
    )
    top: float = Field(1.45, description="height of the chest top (end of spine_3) [m]")
    twist_deg: Range | list[Range] = Field((-12.0, 12.0), description="twist limits [deg]")
    side_deg: Range | list[Range] = Field((-8.0, 8.0), description="side-bend limits [deg]")
    skin_sharpness: PositiveFloat = 1.0

    @model_validator(mode="after")
    def _increasing(self):
        h = list(self.joint_heights) + [self.top]
        if any(b <= a for a, b in zip(h, h[1:])):
            raise ValueError("joint_heights and top must increase strictly (pelvis lowest)")
        for name in ("twist_deg", "side_deg"):
            v = getattr(self, name)
            pairs = v if isinstance(v, list) else [v]
            if isinstance(v, list) and len(v) != 4:
                raise ValueError(f"{name}: one (min, max) pair or four (one per spine joint)")
            for lo, hi in pairs:
                if not (-90.0 <= lo <= hi <= 90.0):
                    raise ValueError(f"{name}: need -90 <= min <= max <= 90 deg, got ({lo}, {hi})")
        return self


class GarmentConfig(Strict):
    around: int = Field(40, ge=8, le=512, description="in-game vertices around the tube")
    rings: int = Field(25, ge=3, le=512, description="in-game vertex rings along the height")
    bottom: float = Field(0.96, description="height of the hem [m]")
    top: float = Field(1.30, description="height of the top ring, attached to the chest [m]")
    ease: NonNegFloat = Field(0.004, description="rest clearance beyond the colliders [m]")
    subdivisions: int = Field(1, ge=1, le=3, description="sim mesh = in-game mesh subdivided n times")
    mesh: str = Field("", description="user mesh with UVs (OBJ/GLB/PLY) replacing the tube")
    attach_band: NonNegFloat = Field(
        0.0, description="vertices within this distance below the top are attached too [m]"
    )

    @model_validator(mode="after")
    def _order(self):
        if self.top <= self.bottom:
            raise ValueError("garment.top must be above garment.bottom")
        return self


class SolverConfig(Strict):
    fps: PositiveFloat = Field(60.0, description="frames per second of the protocol [1/s]")
    substeps: int = Field(16, ge=1, le=256)
    iterations: int = Field(1, ge=1, le=64)
    stretch_compliance: NonNegFloat = Field(1e-7, description="XPBD compliance of edges [m/N]")
    # 0.1, not 1e-4: XPBD only honours a compliance that is not negligible beside the inverse
    # masses, alpha/dt^2 against w_i + w_j (~1e5 1/kg for the ~1 cm sim mesh at 16 substeps
    # of 1/960 s). At 1e-4 (alpha/dt^2 = 92) the bending pairs were as rigid as the edges, the
    # two sets fought, and one Gauss-Seidel sweep per substep settled their conflict with net
    # positive work: self-sustained ~1 s cycles of several mm under the flak shell and at the
    # heavy body's waist (issue 16). At 0.1 (alpha/dt^2 ~ 9e4) bending yields, poses settle,
    # and the normal-map detail is about the same (see results/settle_dev-2core.json).
    bend_compliance: NonNegFloat = Field(0.1, description="XPBD compliance of bending pairs [m/N]")
    damping: NonNegFloat = Field(2.0, description="velocity damping rate [1/s]")
    gravity: Vec3 = (0.0, -9.81, 0.0)
    density: PositiveFloat = Field(0.2, description="areal density of the cloth [kg/m^2]")
    thickness: PositiveFloat = Field(0.004, description="collision thickness [m]")
    friction: NonNegFloat = Field(0.4, le=2.0, description="Coulomb friction coefficient")


class ProtocolConfig(Strict):
    transition_frames: int = Field(24, ge=1, le=10000)
    settle_frames: int = Field(32, ge=0, le=10000)
    settle_damping: NonNegFloat = Field(
        30.0, description="damping rate reached at the end of the settle phase, ramped from solver.damping [1/s]"
    )
    settle_speed: PositiveFloat = Field(0.05, description="max vertex speed to count as settled [m/s]")
    penetration_tolerance: PositiveFloat = Field(
        0.002, description="allowed depth inside a collider's thickness shell [m]"
    )


class DynamicsConfig(Strict):
    """Animations baked dynamically: played at the protocol's frame rate, the cloth's state
    carried from frame to frame (pipeline/bake/dynamic.py), into the bake file's /dynamic."""

    animations: int = Field(0, ge=0, le=4096, description="animations baked dynamically (0: none, and no "
                                                         "/dynamic group)")
    seconds: PositiveFloat = Field(4.0, le=600.0, description="length of each animation [s]")
    hz: tuple[PositiveFloat, PositiveFloat] = Field((0.5, 2.0), description="band of the joints' motion "
                                                                             "frequencies [Hz]")
    test_fraction: float = Field(0.25, ge=0.0, lt=1.0, description="animations held out whole for testing")
    seed: int = 1

    @model_validator(mode="after")
    def _band(self):
        if self.hz[0] > self.hz[1]:
            raise ValueError(f"hz: the band's low end {self.hz[0]} is above its high end {self.hz[1]}")
        return self


class PoseConfig(Strict):
    seed: int = 0
    animations: int = Field(8, ge=0, description="procedural learning animations")
    animation_frames: int = Field(32, ge=1, description="samples taken from each animation")
    sobol: int = Field(256, ge=0, description="quasi-random samples of the limit box")
    file: str = Field("", description="CSV of joint angles [deg], see docs/guide/bake.md")
    test_fraction: float = Field(0.1, ge=0.0, lt=1.0, description="test share of each source's trajectories")
    split: Literal["trajectory", "random"] = Field(
        "trajectory", description="trajectory: an animation is wholly train or test; random: over poses (leaks)")

    @model_validator(mode="after")
    def _some(self):
        if self.animations * self.animation_frames + self.sobol == 0 and not self.file:
            raise ValueError("no poses: set animations, sobol or file")
        return self


class NormalMapConfig(Strict):
    width: int = Field(64, ge=8, le=4096, description="texels around the tube (u)")
    height: int = Field(64, ge=8, le=4096, description="texels along the height (v)")
    fft: Literal["auto", "pyfftw", "numpy"] = "auto"


class DynamicsLearnConfig(Strict):
    """The secondary-motion model of the ``dynamics`` stage, learned where the bake has
    training animations in its /dynamic group (``[dynamics] animations > 0``)."""

    hidden: list[Annotated[int, Field(ge=1, le=4096)]] = Field([64, 64], description="widths of the recurrent "
                                                                                      "model's nonlinear part")
    iterations: int = Field(600, ge=1, le=100000, description="full-batch rollout training steps (Adam)")
    learning_rate: PositiveFloat = 3e-3
    static_weight: PositiveFloat = Field(16.0, description="weight of each per-pose offset against a dynamic frame "
                                                           "in the PCA fit (the basis spans both)")
    pca_every: int = Field(2, ge=1, description="every n-th dynamic training frame enters the PCA fit")
    teleport_factor: float = Field(4.0, ge=1.0, description="a feature jump over this many times the largest "
                                                             "trained per-frame step restarts the player's state "
                                                             "(>= 1: no trained frame restarts, as in training)")
    limit_margin: PositiveFloat = Field(1.5, description="velocity and residual clamps: the trained range x this")
    seed: int = 0


class LearnConfig(Strict):
    """The learning phase: PCA, SwishNet, normal-map database, VQ; the dynamics model where
    the bake has dynamic animations."""

    components: int = Field(32, ge=1, le=4096, description="PCA basis size K")
    hidden: list[Annotated[int, Field(ge=1, le=8192)]] = Field([128, 128], description="MLP hidden widths")
    activation: Literal["elu", "relu", "gelu", "tanh", "silu"] = "elu"
    epochs: int = Field(1500, ge=1, le=100000, description="epoch limit")
    patience: int = Field(150, ge=1, description="epochs without validation improvement before stopping")
    learning_rate: PositiveFloat = 3e-3
    weight_decay: NonNegFloat = 0.0
    batch: int = Field(64, ge=1)
    val_fraction: float = Field(0.15, gt=0.0, lt=0.9, description="training poses held out for early stopping")
    val_split: Literal["pose", "trajectory"] = Field(
        "pose", description="hold out single poses, or whole trajectories (an animation's frames together)")
    schedule: Literal["plateau", "cosine"] = Field(
        "plateau", description="learning rate: halved on a validation plateau, or cosine-annealed to zero over "
                               "the epochs (then all epochs run: no patience stop)")
    loss: Literal["vertex", "standardized"] = Field(
        "vertex", description="squared error in vertex space (one scale for every PCA weight), or on each weight "
                              "standardised to unit variance (equal weight per component)")
    ensemble: int = Field(1, ge=1, le=16, description="networks averaged, stored as one block-diagonal network "
                                                      "(its inference costs as a network that many times wider)")
    seed: int = 0
    database_size: int = Field(128, ge=1, le=65536, description="normal maps kept in the database")
    vq_block: int = Field(4, ge=1, le=64, description="VQ block edge [texels]")
    vq_codebook: int = Field(512, ge=2, le=65536, description="VQ codebook entries per asset")
    dynamics: DynamicsLearnConfig = Field(default_factory=DynamicsLearnConfig)


class BakeConfig(Strict):
    assets: list[str] = Field(min_length=1)
    backend: str = Field("numba", description="cloth solver step backend: any registered backend with a "
                                              "cloth_step stage (built-in or plugin)")
    device: Literal["cpu", "cuda"] = "cpu"
    batch: int = Field(64, ge=1, le=65536, description="poses per solver launch")
    precision: Literal["float64", "float32"] = Field(
        "float64", description="the cloth step's floating point (float32: where the backend offers it, warp; "
                               "its bake differs from float64's by float32 rounding)")

    @property
    def solver_label(self) -> str:
        """backend:device, with the precision where it is not float64 (a bake's identity)."""
        return f"{self.backend}:{self.device}" + ("" if self.precision == "float64" else f":{self.precision}")

    @field_validator("backend")
    @classmethod
    def _registered_solver(cls, name: str) -> str:
        from swishbench.backends.registry import check_solver_backend

        try:
            return check_solver_backend(name, "bake backend")
        except SwishbenchError as e:
            raise ValueError(str(e)) from None


class Config(Strict):
    """A whole bake configuration, as read from one TOML file."""

    bake: BakeConfig
    rig: RigConfig = RigConfig()
    garment: GarmentConfig = GarmentConfig()
    solver: SolverConfig = SolverConfig()
    protocol: ProtocolConfig = ProtocolConfig()
    poses: PoseConfig = PoseConfig()
    dynamics: DynamicsConfig = DynamicsConfig()
    normal_map: NormalMapConfig = NormalMapConfig()
    learn: LearnConfig = LearnConfig()
    bodies: dict[str, Body] = {}
    equipment: dict[str, Equipment] = {}
    assets: dict[str, Asset] = {}

    def asset_names(self) -> list[str]:
        return list(self.bake.assets)

    def hash(self) -> str:
        """Stable hash of everything that determines a bake's bytes."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))


# ----------------------------------------------------------------------------- shipped specs
# bench_configs/ holds one folder per kind of file: the scenes of `swishbench run` (sweep,
# plan, stress, gate), the asset configs of `swishbench bake` / `train` (with assets.toml,
# the presets every config is merged over), and the performance gate's accepted
# regressions. A shipped file is named by its file name alone (``quick.toml``).
SCENES, ASSETS, GATE = "scenes", "assets", "gate"
FOLDERS = {SCENES: "scene", ASSETS: "config", GATE: "accepted regressions"}  # folder -> what its files are
PRESETS = "assets.toml"
ACCEPTED_REGRESSIONS = "accepted_regressions.toml"

# The files that sat in bench_configs/ itself before it was split into folders, and the
# folder each went to. A path to the old place (bench_configs/quick.toml, in a checkout or
# in an installed package) still loads, from the new place, with a MovedSpecWarning, for
# one release: delete this table and _moved() in the next.
MOVED = {
    **dict.fromkeys(("cpu93.toml", "default_scene.toml", "dispatch93.toml", "gate.toml", "madden21.toml",
                     "one_player.toml", "swish93.toml", "tradeoff.toml", "tradeoff_gpu.toml"), SCENES),
    **dict.fromkeys(("assets.toml", "gate_assets.toml", "production.toml", "quick.toml", "swish5.toml"), ASSETS),
    ACCEPTED_REGRESSIONS: GATE,
}
# The modules that resolve a user's path: the warning names the line that called them.
_RESOLVERS = frozenset({__name__, "swishbench.harness.scene.spec"})


class MovedSpecWarning(FutureWarning):
    """A shipped spec named by its path from before bench_configs/ was split into folders.
    A FutureWarning, which Python shows by default (on the command line too), where a
    DeprecationWarning is shown only for code run as ``__main__``."""


def presets_dir() -> Path:
    """The directory of the shipped TOML specs, ``bench_configs/`` with its folders
    (installed wheel or source checkout)."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "bench_configs", here.parent / "bench_configs"):
        if (candidate / ASSETS / PRESETS).is_file():
            return candidate
    raise ConfigError(f"bench_configs/{ASSETS}/{PRESETS} not found beside {here}")


def shipped(folder: str) -> list[str]:
    """The names of the shipped files of one folder of ``bench_configs/``."""
    return sorted(p.name for p in (presets_dir() / folder).glob("*.toml"))


def resolve_spec(path: str | Path, folder: str) -> Path:
    """The file a user named: the path as given where it exists; else a path from before
    the split into folders (``bench_configs/quick.toml``: the file at its new place, with a
    :class:`MovedSpecWarning`); else a shipped spec, by its name (``quick.toml``: looked up
    in ``bench_configs/<folder>/`` first, then in the other folders) or by its path in
    ``bench_configs/`` (``assets/quick.toml``). Otherwise the path as given, which the
    caller reports missing (:func:`missing_spec`)."""
    path = Path(path)
    if path.exists():
        return path
    moved = _moved(path)
    if moved is not None:
        return moved
    if not path.is_absolute():
        root = presets_dir()
        others = [root / f / path for f in FOLDERS if f != folder]
        for candidate in (root / folder / path, *others, root / path):
            if candidate.is_file():
                return candidate
    return path


def _moved(path: Path) -> Path | None:
    """Where a shipped file that ``path`` names at its place before the split into folders
    is now (``X/bench_configs/quick.toml`` -> ``X/bench_configs/assets/quick.toml``: the same
    tree's file), saying so with a :class:`MovedSpecWarning`; None for any other path."""
    folder = MOVED.get(path.name)
    if folder is None or path.parent.name != "bench_configs":
        return None
    new = path.parent / folder / path.name
    if not new.is_file():
        return None
    warnings.warn(f"{path} moved to {new}; the old path stops loading in the next release (the name alone, "
                  f"{path.name}, finds it in either layout)", MovedSpecWarning, stacklevel=_caller_level())
    return new


def _caller_level() -> int:
    """The ``stacklevel`` of the first frame outside the resolving modules, for the warning
    raised by the function that calls this one."""
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_globals.get("__name__") in _RESOLVERS:
        frame, level = frame.f_back, level + 1
    return level


def missing_spec(path: Path, folder: str, what: str | None = None) -> ConfigError:
    """The error for a file that is neither a path nor a shipped spec: it names the file and
    the shipped ones (and their folder)."""
    what = what or FOLDERS[folder]
    return ConfigError(f"{path}: no such {what} file; neither a path (from {Path.cwd()}) nor the name of a shipped "
                       f"{what}: those in {presets_dir() / folder} are {', '.join(shipped(folder))}")


def accepted_regressions_path(tree: Path) -> Path:
    """The accepted regressions of a source tree (a checkout, the gate's worktree of its
    base revision, or an installed package's directory, which holds ``bench_configs/``):
    ``bench_configs/gate/accepted_regressions.toml``, else the file at its place before the
    split into folders, ``bench_configs/accepted_regressions.toml`` (an older revision's
    tree: no warning, that tree is as it was committed). Where neither exists, the new path
    (``load_accepted`` reads a missing file as no entries)."""
    root = Path(tree) / "bench_configs"
    new, old = root / GATE / ACCEPTED_REGRESSIONS, root / ACCEPTED_REGRESSIONS
    return old if not new.is_file() and old.is_file() else new


# ----------------------------------------------------------------------------- loading
def _read_toml(path: Path, what: str = "config") -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what} file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None


# pydantic names the branch of a union in an error's location ("list[BackendSpec]",
# "literal['auto']"): not a key the user wrote.
_UNION_BRANCH = re.compile(r"^[\w-]+\[.*\]$")


def _user_errors(err: ValidationError) -> list[tuple[tuple, dict]]:
    """(location without union branches, error): a union branch that failed on the value as
    a whole (e.g. backends = 'auto' for a list of columns) is left out where another branch
    got further into it."""
    def branch(part) -> bool:
        return isinstance(part, str) and _UNION_BRANCH.match(part) is not None

    out = []
    for e in err.errors():
        whole = bool(e["loc"]) and branch(e["loc"][-1])  # the branch failed on the value itself
        out.append((tuple(p for p in e["loc"] if not branch(p)), e, whole))
    deeper = [loc for loc, _, whole in out if not whole]
    return [(loc, e) for loc, e, whole in out
            if not (whole and any(len(d) > len(loc) and d[:len(loc)] == loc for d in deeper))]


def _format_validation(path: Path, err: ValidationError, model: type[BaseModel]) -> str:
    lines = [f"{path}: invalid configuration"]
    for loc, e in _user_errors(err):
        key = ".".join(str(p) for p in loc) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            parent = _submodel(model, loc[:-1])
            allowed = ", ".join(parent.model_fields) if parent else "see docs/reference/config.md"
            msg = f"unknown key; allowed keys here: {allowed}"
        elif e["type"] == "missing":
            msg = "required key is missing"
        else:
            msg = f"{msg} (got {e.get('input')!r})"
        lines.append(f"  key '{key}': {msg}")
    return "\n".join(lines)


def _submodel(model: type[BaseModel], loc) -> type[BaseModel] | None:
    for part in loc:
        field = model.model_fields.get(str(part)) if isinstance(part, str) else None
        if field is None or not (isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)):
            return None
        model = field.annotation
    return model


def parse_config(data: dict, source: str | Path = "<config>", base_dir: Path | None = None) -> Config:
    """Validate a config dict (the TOML's content) merged over the shipped presets.

    Relative paths (``poses.file``, ``garment.mesh``) are taken from ``base_dir``.
    """
    presets = _read_toml(presets_dir() / ASSETS / PRESETS)
    merged = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    if base_dir is not None:
        for table, key in (("poses", "file"), ("garment", "mesh")):
            value = merged.get(table, {}).get(key)
            if isinstance(value, str) and value and not Path(value).is_absolute():
                merged[table][key] = str((base_dir / value).resolve())
    for table in ("bodies", "equipment", "assets"):
        merged[table] = {**presets.get(table, {}), **data.get(table, {})}
    try:
        cfg = Config.model_validate(merged)
    except ValidationError as e:
        raise ConfigError(_format_validation(Path(source), e, Config)) from None
    _check_references(cfg, source)
    return cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a bake config TOML file: a path, or the name of a shipped config
    (``quick.toml``; :func:`resolve_spec`)."""
    path = resolve_spec(path, ASSETS)
    if not path.exists():
        raise missing_spec(path, ASSETS)
    return parse_config(_read_toml(path), path, base_dir=path.parent)


def _check_references(cfg: Config, source) -> None:
    for name in cfg.bake.assets:
        if name not in cfg.assets:
            raise ConfigError(
                f"{source}: key 'bake.assets': unknown asset '{name}'; "
                f"known assets: {', '.join(sorted(cfg.assets))}"
            )
    for aname, asset in cfg.assets.items():
        if isinstance(asset.body, str) and asset.body not in cfg.bodies:
            raise ConfigError(
                f"{source}: key 'assets.{aname}.body': unknown body '{asset.body}'; "
                f"known bodies: {', '.join(sorted(cfg.bodies))}"
            )
        for item in asset.equipment:
            if isinstance(item, str) and item not in cfg.equipment:
                raise ConfigError(
                    f"{source}: key 'assets.{aname}.equipment': unknown equipment '{item}'; "
                    f"known equipment: {', '.join(sorted(cfg.equipment))}"
                )


def select_assets(cfg: Config, names: list[str] | None) -> list[str]:
    """The assets to bake: ``names`` (each must be in the config or presets) or the config's."""
    if not names:
        return cfg.asset_names()
    for n in names:
        if n not in cfg.assets:
            raise ConfigError(f"--asset: unknown asset '{n}'; known assets: {', '.join(sorted(cfg.assets))}")
    return list(names)


def resolve_asset(cfg: Config, name: str) -> tuple[Body, list[Equipment]]:
    asset = cfg.assets[name]
    body = cfg.bodies[asset.body] if isinstance(asset.body, str) else asset.body
    equipment = [cfg.equipment[e] if isinstance(e, str) else e for e in asset.equipment]
    return body, equipment


def asset_identity(cfg: Config, name: str) -> tuple[str, str]:
    """(hash, canonical JSON) of everything that determines one asset's bake bytes.

    The batch size is left out: a pose's result does not depend on its batch.
    """
    body, equipment = resolve_asset(cfg, name)
    payload = cfg.model_dump(mode="json", exclude={"bodies", "equipment", "assets", "bake", "learn"})
    if cfg.dynamics.animations == 0:  # no dynamic bake: the identity of a file without /dynamic, as before
        payload.pop("dynamics")
    payload["backend"] = cfg.bake.solver_label
    payload["asset"] = {
        "name": name,
        "body": body.model_dump(mode="json"),
        "equipment": [e.model_dump(mode="json") for e in equipment],
    }
    if cfg.poses.file:
        payload["pose_file_sha256"] = _file_sha(cfg.poses.file)
    if cfg.garment.mesh:
        payload["garment_mesh_sha256"] = _file_sha(cfg.garment.mesh)
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16], text


def _file_sha(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
