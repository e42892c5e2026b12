"""What a sweep varies: its axes, their values, and the points (a full grid or a list).

A sweep is a scene's ``[sweep]`` table or ``swishbench sweep --vary KEY=V1,V2`` (the
command line adds to or replaces the table's axes)::

    [sweep]
    mode = "grid"                        # every combination of the axes' values; or "points"
    [sweep.vary]
    precision = ["float64", "float32", "float16"]
    components = [8, 16, 32, 64]
    # points = [{ components = 8 }, { components = 32, precision = "float16" }]   (mode = "points")

Axes are of three kinds, by what a change costs: **runtime** settings (precision, decay,
players) reuse one model; **learning** settings (K, network width and depth, database
size, VQ block and codebook) train a model (cached by what produced it); **bake** settings
(texture size) bake the asset again. Every value is checked before any work, naming the
file and the key with the allowed range.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swishbench.backends.base import DTYPES
from swishbench.errors import ConfigError


@dataclass(frozen=True)
class Axis:
    name: str
    kind: str  # "runtime" | "learn" | "bake"
    parse: Any  # str -> value
    check: Any  # value -> None, or an error text
    help: str


def _int_in(lo, hi):
    return lambda v: None if isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi else \
        f"an integer in [{lo}, {hi}]"


def _float_in(lo, hi_open):
    return lambda v: None if isinstance(v, (int, float)) and not isinstance(v, bool) and lo <= v < hi_open else \
        f"a number in [{lo}, {hi_open})"


def _texture(v):
    if isinstance(v, str) and "x" in v:
        w, _, h = v.partition("x")
        if w.isdigit() and h.isdigit() and 8 <= int(w) <= 4096 and 8 <= int(h) <= 4096:
            return None
    return "'WIDTHxHEIGHT' with each in [8, 4096], e.g. '64x64'"


def _to_number(text: str):
    try:
        return int(text)
    except ValueError:
        return float(text)


AXES = {a.name: a for a in (
    Axis("precision", "runtime", str, lambda v: None if v in DTYPES else f"one of {', '.join(DTYPES)}",
         "compute/storage dtype of every backend column that has it"),
    Axis("decay", "runtime", _to_number, _float_in(0.0, 1.0), "temporal filter decay"),
    Axis("players", "runtime", _to_number, _int_in(1, 100000), "players in the scene (the groups keep their mix)"),
    Axis("components", "learn", _to_number, _int_in(1, 4096), "PCA basis size K"),
    Axis("hidden_width", "learn", _to_number, _int_in(1, 8192), "SwishNet hidden layer width"),
    Axis("hidden_depth", "learn", _to_number, _int_in(1, 16), "SwishNet hidden layers"),
    Axis("database_size", "learn", _to_number, _int_in(1, 65536), "normal maps in the database"),
    Axis("vq_block", "learn", _to_number, _int_in(1, 64), "VQ block edge [texels]"),
    Axis("vq_codebook", "learn", _to_number, _int_in(2, 65536), "VQ codebook entries"),
    Axis("texture", "bake", str, _texture, "normal-map size WIDTHxHEIGHT (bakes again)"),
)}


@dataclass(frozen=True)
class SweepSpec:
    mode: str  # "grid" | "points"
    vary: dict[str, list]
    points_list: tuple[dict, ...] = ()

    def points(self) -> list[dict]:
        """Every point as {axis: value}, in a stable order (grid: the last axis fastest)."""
        if self.mode == "points":
            return [dict(p) for p in self.points_list]
        names = list(self.vary)
        return [dict(zip(names, combo)) for combo in itertools.product(*(self.vary[n] for n in names))]

    def axes(self) -> list[str]:
        if self.mode == "points":
            return list(dict.fromkeys(k for p in self.points_list for k in p))
        return list(self.vary)


def _check_value(source, key: str, axis: str, value) -> None:
    if axis not in AXES:
        raise ConfigError(f"{source}: key '{key}': unknown sweep axis '{axis}'; axes: {', '.join(AXES)}")
    why = AXES[axis].check(value)
    if why:
        raise ConfigError(f"{source}: key '{key}': {value!r} is not allowed; {axis} must be {why}")


def parse_table(table: dict | None, source) -> SweepSpec | None:
    """The scene TOML's ``[sweep]`` table, validated (None if the scene has none)."""
    if not table:
        return None
    unknown = sorted(set(table) - {"mode", "vary", "points"})
    if unknown:
        raise ConfigError(f"{source}: key 'sweep.{unknown[0]}': unknown key; allowed: mode, vary, points")
    mode = table.get("mode", "points" if "points" in table else "grid")
    if mode not in ("grid", "points"):
        raise ConfigError(f"{source}: key 'sweep.mode': {mode!r} is not allowed; choose 'grid' or 'points'")
    if mode == "grid":
        vary = table.get("vary") or {}
        if not isinstance(vary, dict) or not vary:
            raise ConfigError(f"{source}: key 'sweep.vary': a grid needs at least one axis with a list of values; "
                              f"axes: {', '.join(AXES)}")
        out = {}
        for axis, values in vary.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{source}: key 'sweep.vary.{axis}': needs a non-empty list of values")
            for i, v in enumerate(values):
                _check_value(source, f"sweep.vary.{axis}[{i}]", axis, v)
            out[axis] = list(values)
        return SweepSpec("grid", out)
    points = table.get("points")
    if not isinstance(points, list) or not points or not all(isinstance(p, dict) for p in points):
        raise ConfigError(f"{source}: key 'sweep.points': needs a list of tables like {{ components = 8 }}")
    for i, p in enumerate(points):
        for axis, v in p.items():
            _check_value(source, f"sweep.points[{i}].{axis}", axis, v)
    return SweepSpec("points", {}, tuple(dict(p) for p in points))


def parse_vary(options: list[str], base: SweepSpec | None) -> SweepSpec:
    """``--vary KEY=V1,V2`` options on top of the scene's sweep (an axis given replaces the
    table's values; a list of points becomes a grid when axes are added)."""
    vary = dict(base.vary) if base is not None and base.mode == "grid" else {}
    if base is not None and base.mode == "points" and options:
        raise ConfigError("--vary: the scene's sweep is a list of points; --vary needs a grid "
                          "(remove the scene's sweep.points or the --vary options)")
    for opt in options:
        axis, eq, text = opt.partition("=")
        axis = axis.strip()
        if not eq or not text.strip():
            raise ConfigError(f"--vary {opt!r}: expected KEY=V1,V2,... e.g. --vary components=8,16,32")
        if axis not in AXES:
            raise ConfigError(f"--vary {opt!r}: unknown sweep axis '{axis}'; axes: {', '.join(AXES)}")
        values = []
        for part in text.split(","):
            try:
                value = AXES[axis].parse(part.strip())
            except ValueError:
                raise ConfigError(f"--vary {opt!r}: {part.strip()!r} is not a value of {axis}") from None
            _check_value("--vary", f"{axis}", axis, value)
            values.append(value)
        vary[axis] = values
    if not vary:
        if base is not None:
            return base
        raise ConfigError("sweep: nothing to vary; give --vary KEY=V1,V2 or a [sweep] table in the scene")
    return SweepSpec("grid", vary)


def load_sweep_table(path: Path) -> dict | None:
    """The raw ``[sweep]`` table of a scene file (the scene model itself has no sweep)."""
    import tomllib

    try:
        return tomllib.loads(Path(path).read_text()).get("sweep")
    except (OSError, tomllib.TOMLDecodeError):
        return None  # the scene loader reports unreadable files
