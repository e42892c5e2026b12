"""The scene's memory model: what its players need, in bytes, before anything runs.

Swish's Major Allocations table (Lewin et al., SIGGRAPH 2021, the Madden NFL 21 talk) has three rows: the normal-map
database (one VQ-compressed texture array per asset), one normal output texture per
player that shows normal maps, and one vertex-offset buffer per player whose mesh is
deformed. The model computes those rows from the scene alone (asset configs, feature
sets, texture size and format, K, database and VQ sizes), and the per-player rows in
the runtime precision, which the harness checks against what each backend's runtime
really allocated (its tracked allocations).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from swishbench.backends.base import ALLOCATION_NAMES
from swishbench.config import Config
from swishbench.harness.scene.artifacts import tube_vertices
from swishbench.harness.scene.spec import NEEDS_MESH, NEEDS_NORMALS, TEXTURE_FORMATS, Scene

_ITEMSIZE = {"float64": 8, "float32": 4, "float16": 2, "bfloat16": 2}
MAJOR = ("db", "textures", "offsets")  # the paper's rows, in its order


@dataclass(frozen=True)
class AllocationRow:
    key: str  # a key of ALLOCATION_NAMES
    name: str
    single_bytes: int
    count: int

    @property
    def total_bytes(self) -> int:
        return self.single_bytes * self.count

    def as_dict(self) -> dict:
        return {**asdict(self), "total_bytes": self.total_bytes}


def vq_db_bytes(maps: int, height: int, width: int, block: int, codebook: int) -> int:
    """Bytes of one asset's VQ database: RG8 codebook (C, b, b, 2) + per-map block indices
    (uint8 up to 256 entries, else uint16), as :func:`swishbench.pipeline.learn.fit.vq_compress` stores it."""
    index_bytes = 1 if codebook <= 256 else 2
    return codebook * block * block * 2 + maps * math.ceil(height / block) * math.ceil(width / block) * index_bytes


def texel_bytes(fmt: str, precision: str) -> int:
    per = TEXTURE_FORMATS[fmt]
    return 2 * _ITEMSIZE[precision] if per is None else per


def player_counts(scene: Scene) -> dict[str, dict[str, int]]:
    """Per asset: players, those that need mesh deformation, those that need normal maps,
    those that run the dynamics stage."""
    out: dict[str, dict[str, int]] = {}
    for g in scene.players:
        c = out.setdefault(g.asset, {"players": 0, "mesh": 0, "normals": 0, "dynamic": 0})
        c["players"] += g.size
        c["mesh"] += g.size * NEEDS_MESH[g.features]
        c["normals"] += g.size * NEEDS_NORMALS[g.features]
        c["dynamic"] += g.size * g.dynamics
    return out


@dataclass(frozen=True)
class AssetDims:
    """The sizes of one asset that its allocations depend on."""

    vertices: int  # in-game mesh
    map_height: int
    map_width: int
    components: int  # K
    database: int  # normal maps kept
    vq_block: int
    vq_codebook: int

    @classmethod
    def from_config(cls, cfg: Config, vertices: int | None = None) -> "AssetDims":
        """What the asset config will produce (before anything is trained). ``vertices``:
        the in-game mesh's, as its bake holds them (:func:`swishbench.harness.scene.artifacts.game_vertices`);
        the built-in tube's are known from the config alone."""
        if vertices is None:
            if cfg.garment.mesh:
                raise ValueError(f"garment.mesh = {cfg.garment.mesh!r}: a user mesh's vertex count comes from its "
                                 "artifact (artifacts.game_vertices), not from the config")
            vertices = tube_vertices(cfg)
        lc, nm = cfg.learn, cfg.normal_map
        return cls(vertices, nm.height, nm.width, lc.components, lc.database_size, lc.vq_block, lc.vq_codebook)

    @classmethod
    def from_model(cls, model) -> "AssetDims":
        """What a trained model really holds (k-means may keep fewer codes than asked)."""
        h, w = model.map_shape
        return cls(len(model.rest), int(h), int(w), model.components, len(model.db_keys),
                   int(model.vq_codebook.shape[1]), len(model.vq_codebook))

    def db_bytes(self) -> int:
        return vq_db_bytes(self.database, self.map_height, self.map_width, self.vq_block, self.vq_codebook)


def memory_model(scene: Scene, dims: Config | dict[str, AssetDims], precision: str | None = None,
                 texture_format: str | None = None, major_only: bool = True) -> list[AllocationRow]:
    """The scene's allocation rows. ``dims``: per asset, or one asset config for all.
    ``precision`` (default: the scene's) sizes vertex buffers and native textures;
    ``texture_format`` (default: the scene's) the normal output."""
    precision = precision or scene.runtime.precision
    fmt = texture_format or scene.runtime.textures.format
    counts = player_counts(scene)
    if isinstance(dims, Config):
        dims = {a: AssetDims.from_config(dims) for a in counts}
    rows: dict[tuple[str, int], list[int]] = {}  # (key, single bytes) -> [count]

    def add(key, single, count):
        if count:
            rows.setdefault((key, int(single)), [0])[0] += int(count)

    users = {"offsets": "mesh", "positions": "mesh", "normals": "mesh", "rotations": "players", "weights": "players",
             "state": "dynamic"}
    decay = scene.runtime.decay
    for asset, c in counts.items():
        d = dims[asset]
        add("db", d.db_bytes(), 1 if c["normals"] else 0)
        textures = (per_player_bytes("textures", d, precision, decay) if fmt == "native"
                    else d.map_height * d.map_width * texel_bytes(fmt, precision))
        add("textures", textures, c["normals"])
        for key in ("offsets",) if major_only else tuple(users):
            add(key, per_player_bytes(key, d, precision, decay), c[users[key]])
    order = ["db", "textures", "offsets", "positions", "normals", "rotations", "weights", "state"]
    return [AllocationRow(key, ALLOCATION_NAMES[key], single, count[0])
            for (key, single), count in sorted(rows.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1]))]

PER_PLAYER_KEYS = ("textures", "offsets", "positions", "normals", "rotations", "weights", "state")


def per_player_bytes(key: str, d: AssetDims, precision: str, decay: float = 0.0) -> int:
    """Bytes one player takes in buffer ``key`` (native textures: two channels), in the
    buffer's storage dtype (:func:`swishbench.backends.base.buffer_dtype`: half-precision
    runtimes keep positions and rotations in float32, and textures too at a decay their
    format cannot filter)."""
    from swishbench.backends.base import buffer_dtype, buffer_shapes

    shape = buffer_shapes(d.vertices, (d.map_height, d.map_width), d.components)[key]
    return math.prod(shape) * _ITEMSIZE[buffer_dtype(key, precision, decay)]


def runtime_rows(layout, d: AssetDims, precision: str, decay: float = 0.0) -> list[AllocationRow]:
    """The per-player rows of one runtime (or one part of a mixed placement) with ``layout``."""
    return [AllocationRow(k, ALLOCATION_NAMES[k], per_player_bytes(k, d, precision, decay), count)
            for k, count in layout.buffers().items() if k in PER_PLAYER_KEYS]


def total_bytes(rows: list[AllocationRow]) -> int:
    return sum(r.total_bytes for r in rows)


def check_tracked(model_rows: list[AllocationRow], tracked: list[dict]) -> list[dict]:
    """Compare the model's rows with a backend's tracked allocations, per buffer name
    (counts and bytes summed over the scene's runtimes; mixed placements' parts merged)."""
    def sums(items):
        out: dict[str, list[int]] = {}
        for name, count, total in items:
            acc = out.setdefault(name.split(" [")[0], [0, 0])  # mixed placements suffix " [numba:cpu]"
            acc[0] += count
            acc[1] += total
        return out

    want = sums((r.name, r.count, r.total_bytes) for r in model_rows)
    got = sums((a["name"], a["count"], a["total_bytes"]) for a in tracked)
    return [{"name": name, "model_count": w[0], "model_total_bytes": w[1],
             "tracked_count": got.get(name, [0, 0])[0], "tracked_total_bytes": got.get(name, [0, 0])[1],
             "match": got.get(name) == w} for name, w in want.items()]


def human_bytes(n: float) -> str:
    """Like the paper: 3M, 375K, 12K (binary units)."""
    for unit, scale in (("G", 2 ** 30), ("M", 2 ** 20), ("K", 2 ** 10)):
        if n >= scale:
            v = n / scale
            return f"{v:.0f}{unit}" if v >= 10 else f"{v:.1f}{unit}"
    return f"{int(n)}B"


# The paper's Major Allocations (the talk's table), bytes in binary units as printed there.
PAPER_ALLOCATIONS = {
    "db": (3 * 2 ** 20, 5, 15 * 2 ** 20),
    "textures": (375 * 2 ** 10, 93, 35 * 2 ** 20),
    "offsets": (12 * 2 ** 10, 90, 1 * 2 ** 20),
}
PAPER_TOTAL = 51 * 2 ** 20

__all__ = ["memory_model", "check_tracked", "AllocationRow", "AssetDims", "PAPER_ALLOCATIONS", "PAPER_TOTAL", "human_bytes",
           "player_counts", "vq_db_bytes"]
