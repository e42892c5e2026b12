"""Generate the reference pages of the manual from the code, at build time.

Run by the ``gen-files`` plugin of ``mkdocs.yml`` (``mkdocs build`` / ``mkdocs serve``); every
page it writes is virtual (nothing lands in ``docs/``), so the pages follow the code:

- ``reference/cli.md``: every command and subcommand of the typer app ``swishbench.cli:app``,
  from the click command typer builds (usage, arguments, options, defaults, help);
- ``reference/scene.md``: the scene TOML, from the pydantic model ``Scene``'s JSON schema, and
  the sweep axes (``harness.scene.sweep_spec.AXES``);
- ``reference/config.md``: the bake/learn config TOML, from ``swishbench.config.Config``;
- ``reference/schemas.md``: the result JSON schemas of ``harness.records.schema``;
- ``reference/backend-contract.md``: ``swishbench.backends.base``'s docstrings and signatures;
- ``reference/backends.md``: the built-in backends' dtypes, stages and runtime options;
- ``reference/tolerances.md``: the conformance tolerances, the stress bounds and cases, the
  comparison's accuracy tolerances.

It runs on its own too: ``python docs/gen_reference.py OUT`` writes the pages under OUT.
"""

from __future__ import annotations

import inspect
import json
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

GENERATED = ("!!! note \"Generated\"\n    This page is generated from the code by `docs/gen_reference.py` at every "
             "build of the manual: edit the code (its help texts, models, schemas or docstrings), not this page.\n")


# ----------------------------------------------------------------------------- helpers
def cell(text) -> str:
    """A Markdown table cell: one line, pipes escaped, ``<`` and ``>`` outside code spans
    escaped (``<asset>.h5`` is text, not an HTML tag)."""
    text = " ".join(("" if text is None else str(text)).split())
    parts = text.split("`")
    for i in range(0, len(parts), 2):  # the even parts lie outside code spans
        parts[i] = parts[i].replace("<", "&lt;").replace(">", "&gt;")
    return "`".join(parts).replace("|", "\\|")


def number(v) -> str:
    """1e-09 -> 1e-9, 0.0002 -> 2e-4, 0.15 -> 0.15."""
    if v == 0 or abs(v) >= 1e-2:
        return f"{v:g}"
    mantissa, exp = f"{v:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exp)}"


def code(text) -> str:
    """An inline code span that survives backticks inside."""
    text = str(text)
    return f"`` {text} ``" if "`" in text else f"`{text}`"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


_ROLE = re.compile(r":(?:class|meth|func|data|attr|mod|exc|obj):`~?([^`]+)`")


def rest_to_md(doc: str | None) -> str:
    """Docstring text (reST-flavoured) as Markdown: roles and double backticks become code
    spans, a paragraph ending in ``::`` introduces an indented code block."""
    if not doc:
        return ""

    def role(m):
        name = m.group(1)
        if m.group(0).startswith(":meth:") or m.group(0).startswith(":func:"):
            name += "()"
        return f"`{name}`"

    text = _ROLE.sub(role, doc)
    text = re.sub(r"``([^`]+)``", r"`\1`", text)
    text = re.sub(r"::\n", ":\n", text)
    out, prev = [], ""
    for line in text.splitlines():
        # Python-Markdown needs a blank line before a list that follows a paragraph.
        if re.match(r"^\s*[-*] ", line) and prev.strip() and not re.match(r"^\s*[-*] ", prev) \
                and not prev.startswith(" "):
            out.append("")
        out.append(line)
        prev = line
    return "\n".join(out).strip() + "\n"


def json_text(value) -> str:
    return json.dumps(value, ensure_ascii=False)


# ----------------------------------------------------------------------------- CLI
def _commands(group, ctx):
    """(name, command, context) of a group's commands, in registration order."""
    for name, cmd in group.commands.items():
        yield name, cmd, cmd.make_context(name, [], parent=ctx, resilient_parsing=True)


def _param_rows(cmd, ctx) -> tuple[list[list[str]], list[list[str]]]:
    args, opts = [], []
    for p in cmd.params:
        if getattr(p, "hidden", False):
            continue
        record = p.get_help_record(ctx)
        if getattr(p, "param_type_name", "") == "argument":
            name = (p.metavar or p.name).upper()
            help_text = record[1] if record else ""
            tail = [] if p.required else ["optional"]
            if getattr(p, "nargs", 1) == -1:
                tail.append("one or more")
            help_text = help_text.replace("  [required]", "").replace(" [required]", "")
            args.append([code(name), help_text + (f" ({', '.join(tail)})" if tail else "")])
        else:
            if record is None:
                continue
            opts.append([code(record[0]), record[1]])
    return args, opts


def _usage(cmd, ctx) -> str:
    pieces = ["[OPTIONS]"]
    for p in cmd.params:
        if getattr(p, "param_type_name", "") != "argument":
            continue
        name = (p.metavar or p.name).upper() + ("..." if getattr(p, "nargs", 1) == -1 else "")
        pieces.append(name if p.required else f"[{name}]")
    if hasattr(cmd, "commands"):
        pieces.append("COMMAND [ARGS]...")
    return f"{ctx.command_path} {' '.join(pieces)}"


def _command_section(name_path: str, cmd, ctx, level: int) -> str:
    out = [f"{'#' * level} `{name_path}`\n"]
    help_text = inspect.cleandoc(cmd.help or "")
    if help_text:
        out.append(help_text + "\n")
    out.append("```\n" + _usage(cmd, ctx) + "\n```\n")
    args, opts = _param_rows(cmd, ctx)
    if args:
        out.append(table(["Argument", "Meaning"], args))
    if opts:
        out.append(table(["Option", "Meaning"], opts))
    return "\n".join(out)


def cli_page() -> str:
    import typer.main

    from swishbench.cli import app

    root = typer.main.get_command(app)
    ctx = root.make_context("swishbench", [], resilient_parsing=True)
    shown, hidden, summary = [], [], []
    for name, cmd, sub in _commands(root, ctx):
        is_hidden = getattr(cmd, "hidden", False)
        target, level = (hidden, 3) if is_hidden else (shown, 2)
        first = inspect.cleandoc(cmd.help or "").split("\n\n")[0].replace("\n", " ")
        if not is_hidden:
            summary.append([f"[`swishbench {name}`](#swishbench-{name})", first])
        target.append(_command_section(f"swishbench {name}", cmd, sub, level))
        for sname, scmd, ssub in (_commands(cmd, sub) if hasattr(cmd, "commands") else ()):
            sfirst = inspect.cleandoc(scmd.help or "").split("\n\n")[0].replace("\n", " ")
            summary.append([f"[`swishbench {name} {sname}`](#swishbench-{name}-{sname})", sfirst])
            target.append(_command_section(f"swishbench {name} {sname}", scmd, ssub, level + 1))
    intro = (f"# Command line\n\n{GENERATED}\n{inspect.cleandoc(root.help or '')} Every command takes `--help`. "
             "Bad input exits with status 2 and one message naming the file, key or option; "
             "`compare` and `gate` also exit 1 (a regression) and 3 (could not judge), see "
             "[Compare and gate](../guide/compare-and-gate.md).\n\n")
    page = intro + table(["Command", "What it does"], summary) + "\n" + "\n".join(shown)
    if hidden:
        page += ("\n## Internal commands\n\nStarted by other commands, not by hand; listed so that every "
                 "registered command is documented.\n\n" + "\n".join(hidden))
    return page


# ----------------------------------------------------------------------------- TOML models
def _resolve(schema: dict, defs: dict) -> dict:
    if "$ref" in schema:
        return {**defs[schema["$ref"].split("/")[-1]], **{k: v for k, v in schema.items() if k != "$ref"}}
    return schema


def _type_text(s: dict, defs: dict) -> str:
    if "$ref" in s:
        return "table"
    if "const" in s:
        return json_text(s["const"])
    if "enum" in s:
        return " | ".join(json_text(v) for v in s["enum"])
    if "anyOf" in s:
        kinds = [_type_text(a, defs) for a in s["anyOf"] if a.get("type") != "null"]
        text = " or ".join(dict.fromkeys(kinds))
        return text + (" (or unset)" if any(a.get("type") == "null" for a in s["anyOf"]) else "")
    t = s.get("type")
    if t == "array":
        if "prefixItems" in s:
            return "[" + ", ".join(_type_text(i, defs) for i in s["prefixItems"]) + "]"
        return f"array of {_type_text(s.get('items', {}), defs)}"
    if t == "object":
        extra = s.get("additionalProperties")
        if isinstance(extra, dict) and extra:
            return f"table of {_type_text(extra, defs)}"
        return "table"
    return {"number": "float", "integer": "int", "string": "string", "boolean": "bool"}.get(t, t or "any")


def _constraints(s: dict) -> str:
    parts = []
    for key, word in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("exclusiveMaximum", "<")):
        if key in s:
            parts.append(f"{word} {s[key]}")
    for key, word in (("minItems", ">="), ("minLength", ">="), ("maxItems", "<="), ("maxLength", "<=")):
        if key in s and "prefixItems" not in s:
            parts.append(f"length {word} {s[key]}")
    for a in s.get("anyOf", []):
        inner = _constraints(a)
        if inner:
            parts.append(inner)
    if s.get("type") == "array" and isinstance(s.get("items"), dict):
        inner = _constraints(s["items"])
        if inner:
            parts.append("each " + inner)
    return ", ".join(parts)


def _is_table(s: dict, defs: dict) -> tuple[str, dict] | None:
    """('table' | 'array' | 'map', the model's schema) where a key holds a model."""
    if "$ref" in s:
        return "table", _resolve(s, defs)
    for a in s.get("anyOf", []):
        if a.get("type") == "array" and "$ref" in a.get("items", {}):
            return "array", _resolve(a["items"], defs)
    if s.get("type") == "array" and "$ref" in s.get("items", {}):
        return "array", _resolve(s["items"], defs)
    extra = s.get("additionalProperties")
    if s.get("type") == "object" and isinstance(extra, dict) and "$ref" in extra:
        return "map", _resolve(extra, defs)
    return None


def _model_sections(schema: dict, path: str, kind: str, defs: dict, out: list[str], root: bool = False) -> None:
    header = {"table": f"[{path}]", "array": f"[[{path}]]", "map": f"[{path}.NAME]"}[kind] if path else "top level"
    out.append(f"### `{header}`\n" if path else "### Top-level keys\n")
    if schema.get("description"):
        out.append(rest_to_md(schema["description"]))
    if kind == "map":
        out.append(f"A table of such tables, one per name (`[{path}.my_name]`).\n")
    if kind == "array":
        out.append(f"An array of tables: repeat `[[{path}]]` once per entry, or write them inline, "
                   f"`{path.split('.')[-1]} = [{{ ... }}, {{ ... }}]`.\n")
    required = set(schema.get("required", []))
    rows, nested = [], []
    for key, prop in schema.get("properties", {}).items():
        sub = _is_table(prop, defs)
        default = "required" if key in required else (
            "(see the table)" if sub and sub[0] == "table" else json_text(prop.get("default")))
        rows.append([code(key), _type_text(prop, defs), default, _constraints(prop),
                     prop.get("description", "")])
        if sub:
            nested.append((key, sub))
    out.append(table(["Key", "Type", "Default", "Allowed", "Meaning"], rows))
    if schema.get("additionalProperties") is False:
        out.append("Other keys are refused (the error names the file and the key).\n")
    here = f"{path}.NAME" if kind == "map" else path  # keys of a map's entries: [bodies.NAME.key]
    for key, (sub_kind, sub_schema) in nested:
        _model_sections(sub_schema, f"{here}.{key}" if here else key, sub_kind, defs, out)


def model_reference(model) -> str:
    schema = model.model_json_schema()
    out: list[str] = []
    _model_sections(schema, "", "table", schema.get("$defs", {}), out, root=True)
    return "\n".join(out)


def _shipped(folder: str) -> list[list[str]]:
    rows = []
    for p in sorted((ROOT / "bench_configs" / folder).glob("*.toml")):
        try:
            data = tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError):
            continue
        comment = []
        for line in p.read_text().splitlines():
            if not line.startswith("#"):
                if comment:
                    break
                continue
            comment.append(line[1:].strip())
        first = " ".join(comment).split(". ")[0].rstrip(".")
        what = (data.get("scene") or {}).get("description") or first
        rows.append([code(p.name), what])
    return rows


def scene_page() -> str:
    from swishbench.harness.scene import spec
    from swishbench.harness.scene.sweep_spec import AXES

    out = [f"# Scene TOML\n\n{GENERATED}", rest_to_md(spec.__doc__),
           "A scene is given to `swishbench run`, `plan`, `sweep`, `stress` and `gate` as a path, or by the "
           "file name of a shipped scene in `bench_configs/scenes/`. How to write one: "
           "[Scenes](../guide/scenes.md).\n",
           "## Shipped scenes\n", table(["File", "What it is"], _shipped("scenes")),
           "## Keys\n", model_reference(spec.Scene),
           "### Placements\n\nA placement is `backend:device` (`numba:cpu`, `warp:cuda`, a plugin's name). "
           f"Stage keys of a placement table: {', '.join(code(s) for s in spec.RUNTIME_STAGES)} and `rest` (every "
           f"stage not named). Feature sets: {', '.join(code(f) for f in spec.FEATURES)}. Texture output formats "
           "of the memory model (bytes a texel; `native`: two channels in the runtime precision): "
           + ", ".join(f"{code(k)} ({v if v is not None else 'native'})" for k, v in spec.TEXTURE_FORMATS.items())
           + ".\n",
           "## Sweep axes (`[sweep]`, `swishbench sweep --vary`)\n",
           rest_to_md(sys.modules["swishbench.harness.scene.sweep_spec"].__doc__),
           table(["Axis", "Kind (what a change rebuilds)", "Meaning"],
                 [[code(a.name), a.kind, a.help] for a in AXES.values()])]
    return "\n".join(out)


def config_page() -> str:
    import swishbench.config as config

    return "\n".join([
        f"# Bake and learn config TOML\n\n{GENERATED}", rest_to_md(config.__doc__),
        "`swishbench bake`, `train` and a scene's `assets_config` take such a file, or the file name of a "
        "shipped one in `bench_configs/assets/`. See [The bake](../guide/bake.md) and "
        "[Learning](../guide/learning.md).\n",
        "## Shipped configs\n", table(["File", "What it is"], _shipped("assets")),
        "## Keys\n", model_reference(config.Config)])


# ----------------------------------------------------------------------------- JSON schemas
def _schema_rows(s: dict, path: str, required: bool, rows: list) -> None:
    t = s.get("type")
    names = {"number": "number", "integer": "integer", "string": "string", "boolean": "boolean",
             "object": "object", "array": "array", "null": "null"}
    if "enum" in s:
        kind = " | ".join(json_text(v) for v in s["enum"])
    elif "const" in s:
        kind = "const " + json_text(s["const"])
    elif isinstance(t, list):
        kind = " or ".join(names.get(x, x) for x in t)
    elif t == "array" and isinstance(s.get("items"), dict) and s["items"].get("type"):
        kind = f"array of {s['items']['type']}"
    else:
        kind = names.get(t, "any") if t else "any"
    for key, word in (("minimum", ">="), ("minItems", ">="), ("maximum", "<=")):
        if key in s:
            kind += f" ({'length ' if key == 'minItems' else ''}{word} {s[key]})"
    if path:
        rows.append([code(path), kind, "yes" if required else "", s.get("description", "")])
    req = set(s.get("required", []))
    for key, prop in s.get("properties", {}).items():
        _schema_rows(prop, f"{path}.{key}" if path else key, key in req, rows)
    items = s.get("items")
    if isinstance(items, dict) and (items.get("properties") or items.get("required")):
        req_i = set(items.get("required", []))
        for key, prop in items.get("properties", {}).items():
            _schema_rows(prop, f"{path}[].{key}", key in req_i, rows)
        for key in items.get("required", []):
            if key not in items.get("properties", {}):
                rows.append([code(f"{path}[].{key}"), "any", "yes", ""])
    for key in s.get("required", []):
        if key not in s.get("properties", {}):
            rows.append([code(f"{path}.{key}" if path else key), "any", "yes", ""])


def schemas_page() -> str:
    from swishbench.harness.records import schema as sch

    out = [f"# Result JSON schemas\n\n{GENERATED}", rest_to_md(sch.__doc__),
           "Every file below is validated against its schema before it is written (`jsonschema`, draft "
           "2020-12). A field that is not listed may be present: the schemas fix what readers may rely on, "
           "not everything a writer adds.\n"]
    published = [(n, getattr(sch, n)) for n in dir(sch) if n.endswith("_SCHEMA") and isinstance(getattr(sch, n), dict)]
    order = {"RUN_SCHEMA": 0, "SWEEP_SCHEMA": 1, "PLAN_SCHEMA": 2}
    published.sort(key=lambda x: (order.get(x[0], 9), x[0]))
    writers = {"RUN_SCHEMA": "`swishbench run --json`", "SWEEP_SCHEMA": "`swishbench sweep --json`",
               "PLAN_SCHEMA": "`swishbench plan --json`",
               "LEARNING_CURVE_SCHEMA": "`swishbench learning-curve --json`",
               "ACTIVE_POSES_SCHEMA": "`swishbench learning-curve --active --json`"}
    for name, s in published:
        ident = s.get("properties", {}).get("schema", {}).get("const", "?")
        out.append(f"## `{ident}` ({s.get('title', name)})\n")
        out.append(f"Written by {writers.get(name, 'swishbench')}; `swishbench.harness.records.schema.{name}`.\n")
        if name == "RUN_SCHEMA":
            out.append(f"Readable versions: {', '.join(code(v) for v in sch.READABLE)}.\n")
        rows: list = []
        _schema_rows(s, "", True, rows)
        out.append(table(["Field", "Type", "Required", "Meaning"], rows))
        out.append(f'??? abstract "The whole schema ({name})"\n\n    ```json\n'
                   + "\n".join("    " + line for line in json.dumps(s, indent=2).splitlines()) + "\n    ```\n")
    have = {n for n, _ in published}
    unpublished = [("STRESS_SCHEMA", "`swishbench.stress/1`", "`swishbench stress --json`"),
                   ("GATE_SCHEMA", "the gate's result", "`swishbench gate --json`"),
                   ("COMPARE_SCHEMA", "the comparison", "`swishbench compare --json`"),
                   ("HISTORY_SCHEMA", "the series and their steps", "`swishbench history show --json`"),
                   ("TRAIN_SCHEMA", "the learning reports", "`swishbench train --json`")]
    missing = [u for u in unpublished if u[0] not in have]
    if missing:
        out.append("## Files with no published schema yet\n\nThese are written as JSON but have no schema in "
                   "`harness/records/schema.py`: their fields may change without a new version. "
                   "`swishbench record` still reads the stress and gate files.\n")
        out.append(table(["File", "Written by"], [[m[1], m[2]] for m in missing]))
    return "\n".join(out)


# ----------------------------------------------------------------------------- backend contract
def _signature(obj, name: str) -> str:
    try:
        sig = str(inspect.signature(obj))
    except (TypeError, ValueError):
        sig = "(...)"
    sig = re.sub(r"<function (\w+) at 0x[0-9a-f]+>", r"\1", sig)
    sig = re.sub(r"(:|->) \"'([^']*)'\"", r"\1 \2", sig)  # "'Backend'": a quoted annotation
    sig = re.sub(r"(:|->) '([^']*)'", r"\1 \2", sig)  # postponed annotations read as strings
    return f"{name}{sig}"


def _members(cls) -> list[tuple[str, object, str]]:
    out = []
    for name, value in cls.__dict__.items():
        if name.startswith("_") and name != "__init__":
            continue
        kind = "method"
        if isinstance(value, classmethod):
            kind, value = "classmethod", value.__func__
        elif isinstance(value, staticmethod):
            kind, value = "staticmethod", value.__func__
        elif isinstance(value, property):
            kind = "property"
        elif not callable(value):
            continue
        out.append((name, value, kind))
    return out


def _own_doc(obj) -> str:
    """The object's own docstring (not one inherited from a base, as ``inspect.getdoc`` gives)."""
    return inspect.cleandoc(obj.__doc__) if getattr(obj, "__doc__", None) else ""


def _clean_self(sig: str) -> str:
    return sig.replace("(self, ", "(").replace("(self)", "()").replace("(cls, ", "(").replace("(cls)", "()")


def _class_section(cls) -> str:
    bases = ", ".join(b.__name__ for b in cls.__bases__ if b is not object)
    out = [f"## `{cls.__name__}`" + (f" ({bases})" if bases else "") + "\n", rest_to_md(_own_doc(cls))]
    attrs = [(k, v) for k, v in cls.__dict__.items()
             if not k.startswith("_") and not callable(v) and not isinstance(v, (property, classmethod, staticmethod))]
    if attrs:
        out.append(table(["Class attribute", "Value"], [[code(k), code(repr(v))] for k, v in attrs]))
    for name, value, kind in _members(cls):
        if kind == "property":
            out.append(f"### `{cls.__name__}.{name}`\n\n*Property.*\n")
            out.append(rest_to_md(_own_doc(value.fget)))
            continue
        title = cls.__name__ if name == "__init__" else f"{cls.__name__}.{name}"
        out.append(f"### `{title}`\n")
        out.append("```python\n" + _clean_self(_signature(value, title)) + "\n```\n")
        notes = [] if kind == "method" else [kind.capitalize() + "."]
        if getattr(value, "__isabstractmethod__", False):
            notes.append("Abstract: every subclass implements it.")
        if notes:
            out.append("*" + " ".join(notes) + "*\n")
        out.append(rest_to_md(_own_doc(value)))
    return "\n".join(out)


def contract_page() -> str:
    from swishbench.backends import base

    consts = table(["Name", "Value"], [[code(n), code(repr(getattr(base, n)))]
                                       for n in ("STAGES", "RUNTIME_STAGES", "DTYPES", "WIDE_BUFFERS", "HALF_DTYPES")])
    allocations = table(["Key", "Name in the report"], [[code(k), v] for k, v in base.ALLOCATION_NAMES.items()])
    funcs = []
    for name in ("buffer_shapes", "buffer_dtype", "filter_resolves", "gpu_flush_bytes"):
        f = getattr(base, name)
        funcs.append(f"### `{name}`\n\n```python\n{_signature(f, name)}\n```\n\n{rest_to_md(_own_doc(f))}")
    classes = [base.Backend, base.Runtime, base.HostRuntime, base.Layout, base.Timer, base.ClothSolver,
               base.Allocation, base.AllocationTracker, base.CapabilityError]
    return "\n".join([f"# Backend contract\n\n{GENERATED}",
                      "From `swishbench/backends/base.py`. How to write a backend: "
                      "[Backends and plugins](../guide/backends.md).\n",
                      rest_to_md(base.__doc__), "## Constants\n", consts,
                      "Buffer keys of `AllocationTracker.record` (the first three are Swish's Major Allocations):\n",
                      allocations, "## Functions\n", *funcs, *[_class_section(c) for c in classes]])


def backends_page() -> str:
    import importlib

    from swishbench.backends.registry import BUILTIN, ENTRY_POINT_GROUP

    out = [f"# Built-in backends\n\n{GENERATED}",
           f"Each backend's class attributes and its runtime's `OPTIONS`; found by name (plugins by the entry-point "
           f"group `{ENTRY_POINT_GROUP}`). `swishbench backends` lists what is installed and usable on this "
           "machine, with the reason where a framework is missing. Options go in a scene column's "
           "`options = { <backend> = { ... } }`; an unknown key is refused naming the known ones.\n"]
    for name, target in BUILTIN.items():
        module, _, attr = target.partition(":")
        cls = getattr(importlib.import_module(module), attr)
        out.append(f"## `{name}`\n")
        out.append(f"`{target}`. {cell(getattr(cls, 'notes', ''))}\n")
        out.append(table(["dtypes", "stages", "default dtype"],
                         [[", ".join(cls.dtypes), ", ".join(cls.stages), cls.default_dtype]]))
        rt = cls.runtime_class
        opts = getattr(rt, "OPTIONS", None) if rt else None
        if isinstance(opts, dict) and opts:
            out.append(table(["Option", "Meaning"], [[code(k), v] for k, v in opts.items()]))
        elif opts:
            out.append("Options: " + ", ".join(code(o) for o in opts) + " (see the runtime's docstring below).\n")
        else:
            out.append("No runtime options.\n")
        if rt is not None and inspect.getdoc(rt):
            out.append(f'??? info "{rt.__name__}"\n\n' + "\n".join(
                "    " + line for line in rest_to_md(inspect.getdoc(rt)).splitlines()) + "\n")
    return "\n".join(out)


# ----------------------------------------------------------------------------- tolerances
BAKE_TOLERANCES = [  # checked by tests/test_solver.py, test_bake.py, test_settle.py, test_normalmap.py
    ("numba vs numpy reference, per pose (solver and bake)",
     "1e-6 m (solver), 1e-5 m (bake, float32 file); bit-identical in practice"),
    ("pinned hanging cloth, edge stretch once settled", "<= 3 % (16 substeps, compliance 1e-7 m/N)"),
    ("penetration after the bake", "<= `penetration_tolerance` (2 mm) inside the `thickness` (4 mm) shell"),
    ("spectral vs analytic derivatives of a band-limited height field", "1e-9 relative"),
    ("normal maps vs analytic normals", "< 1e-6 deg (float64), < 3e-5 deg (float32 output)"),
    ("numpy.fft vs pyFFTW", "1e-10"),
]


def tolerances_page() -> str:
    from swishbench.harness.measure import dtype_bounds
    from swishbench.harness.stats import compare
    from swishbench.harness.stress import CASES
    from swishbench.testing import conformance, solver

    tol = conformance.TOLERANCES
    keys = list(next(iter(tol.values())))
    bounds = dtype_bounds.BOUNDS
    bkeys = list(next(iter(bounds.values())))
    return "\n".join([
        f"# Tolerances\n\n{GENERATED}",
        "## Conformance (every stage of a backend against the float64 reference)\n",
        f"`swishbench.testing.conformance.TOLERANCES`: weights relative to their largest magnitude; positions in "
        "metres; normals and textures absolute; select: slack on the squared distance of the chosen key, "
        "relative to the squared key scale (near-ties may pick either key). Sizes "
        f"(players, mesh): {', '.join(map(str, conformance.SIZES))}; partial layouts (mesh players, normal-map "
        f"players): {', '.join(map(str, conformance.LAYOUTS))}.\n",
        table(["dtype", *keys], [[d, *[number(v[k]) for k in keys]] for d, v in tol.items()]),
        f"A plugin's cloth solver: positions and velocities within `SOLVER_TOL_M` = {number(solver.SOLVER_TOL_M)} m of the "
        "numpy reference per pose (`swishbench.testing.solver.check_cloth_step`).\n",
        "## Stress: defined behaviour at ordinary poses\n",
        "`swishbench.harness.measure.dtype_bounds.BOUNDS`: the largest deviation from float64 over a case's players "
        "(`swishbench stress`, tested on every CPU backend).\n",
        table(["dtype", *bkeys], [[d, *[number(v[k]) for k in bkeys]] for d, v in bounds.items()]),
        "Over 1000 frames of the temporal filter the texture may drift this much more (deg): "
        + ", ".join(f"{d} {number(v)}" for d, v in dtype_bounds.TEMPORAL_DRIFT_DEG.items()) + ".\n",
        "### Stress cases\n",
        table(["Case", "What it drives"], [[code(c.name), c.description] for c in CASES]),
        "## Accuracy in `compare` and `gate`\n",
        "`swishbench.harness.stats.compare.ACCURACY_TOLERANCES`: a change beyond these (deterministic for given "
        "artifacts and code, so no statistics) is a regression.\n",
        table(["Figure", "Tolerance"], [[code(k), number(v)] for k, v in compare.ACCURACY_TOLERANCES.items()]),
        "## The bake (written down, tested)\n",
        table(["Check", "Tolerance"], [list(r) for r in BAKE_TOLERANCES]),
    ])


PAGES = {
    "reference/cli.md": cli_page,
    "reference/scene.md": scene_page,
    "reference/config.md": config_page,
    "reference/schemas.md": schemas_page,
    "reference/backend-contract.md": contract_page,
    "reference/backends.md": backends_page,
    "reference/tolerances.md": tolerances_page,
}


def write_all(opener) -> None:
    for path, make in PAGES.items():
        with opener(path) as f:
            f.write(make())


if "mkdocs_gen_files" not in sys.modules:  # on its own: python docs/gen_reference.py OUT
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/gen_reference.py OUT (mkdocs runs it through the gen-files plugin)")
    out_dir = Path(sys.argv[1])

    def _open(path):
        (out_dir / path).parent.mkdir(parents=True, exist_ok=True)
        return open(out_dir / path, "w")

    write_all(_open)
else:  # run by mkdocs-gen-files
    import mkdocs_gen_files

    write_all(lambda path: mkdocs_gen_files.open(path, "w"))
    for path in PAGES:
        mkdocs_gen_files.set_edit_path(path, "gen_reference.py")
