"""Option parsing and output writing shared by the harness commands."""

from __future__ import annotations

import json
from pathlib import Path

from swishbench.errors import ConfigError


def parse_players(text: str | None) -> list[int] | None:
    """'1,22,93' -> [1, 22, 93] (None when not given)."""
    if not text:
        return None
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--players: expected comma-separated player counts like 1,22,93,1024, got {text!r}") from None
    if not values or min(values) < 1:
        raise ConfigError(f"--players: every count must be >= 1, got {text!r}")
    return values


def parse_threshold(text: str) -> float:
    """'10%' or '0.1' -> 0.1."""
    try:
        value = float(text.rstrip("%")) / (100.0 if text.endswith("%") else 1.0)
    except ValueError:
        raise ConfigError(f"--threshold: expected a percentage like 10% or a fraction like 0.1, got {text!r}") from None
    if not 0.0 < value < 10.0:
        raise ConfigError(f"--threshold: must be above 0, got {text!r}")
    return value


def split_columns(text: str | None) -> list[str] | None:
    """The ``--columns`` list: comma-separated column labels of the scene (None: all)."""
    return text.split(",") if text else None


def accepted_default() -> Path:
    """The accepted regressions shipped with the package (``bench_configs/gate/``)."""
    from swishbench.config import accepted_regressions_path, presets_dir

    return accepted_regressions_path(presets_dir().parent)


def check_validator(record: str) -> None:
    """Before a long measurement: the validator of ``record`` (jsonschema) is installed, so a
    command does not end, measured, without its record for want of it."""
    try:
        import jsonschema  # noqa: F401  (validate() needs it)
    except ImportError:
        raise ConfigError(f"{record}: the record is validated with jsonschema, which is not installed "
                          "(pip install 'jsonschema>=4.18')") from None


def check_json_output(path: Path | None) -> None:
    """:func:`check_validator` for a ``--json`` record, when one is asked for."""
    if path is not None:
        check_validator(f"--json {path}")


def write_json(path: Path, data: dict, schema: dict) -> None:
    """Validate ``data`` against ``schema``, then write it atomically (a temporary file renamed)."""
    from swishbench.harness.records.schema import validate

    validate(data, schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def write_text(path: Path, text: str, console) -> None:
    """Write a report file (its folder made first) and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    console.print(f"wrote {path}")


def scene_columns(columns: str | None, backends: str | None, console) -> list[str] | None:
    """The scene columns chosen by ``--columns`` (or its old spelling ``--backends``,
    kept for one release with a deprecation message: a column is a label of the scene's
    [[backends]] tables, not a backend name)."""
    if backends is not None:
        if columns is not None:
            raise ConfigError("--backends is the old name of --columns: give one of them")
        console.print("[yellow]deprecated:[/] --backends names scene columns here; say --columns "
                      "(the old name goes in the next release)")
        columns = backends
    return split_columns(columns)
