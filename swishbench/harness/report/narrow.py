"""A run's tables for a terminal too narrow for one wide column a backend (80 columns).

The figures a newcomer reads first, folded so that no cell wraps: the cost per player as
one table with a short column a backend (as many tables as the width needs); the
accuracy and the allocations as one line a figure where every backend agrees to the
digits shown ("all columns"), and one line a backend only where they differ. The full
figures (thread and process time, IQR, roofline) are in the wide layout, the Markdown and
the JSON.
"""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from swishbench.harness.report.run_report import (
    TIMER_WORDS,
    _fmt,
    accuracy_rows,
    device_memory_text,
    major_allocations,
    memory_check_text,
    merged_steps,
)

SHORT_STAGES = {"upload": "upload", "inference": "inference", "dynamics": "dynamics", "deform": "deform",
                "select": "select",
                "unpack": "unpack", "frame": "frame"}
LABEL_WIDTH = 13  # the stage column: the longest short stage name, or a transfer's, cut at this
CELL_WIDTH = 8  # a cost cell ("0.0678", "1,234") or a short column name
PADDING = 3  # rich's cell padding and rule between columns


def short_name(b: dict, backends: list[dict]) -> str:
    """A column's name without the device where every column is on the CPU ("numba:cpu" ->
    "numba"); where some name is still longer than a cell, every column goes by a letter
    (A, B, ...) and :func:`legend` names them."""
    if _lettered(backends):
        return chr(ord("A") + backends.index(b)) if len(backends) <= 26 else str(backends.index(b) + 1)
    name = b["name"]
    all_cpu = all(c["name"].endswith(":cpu") for c in backends)
    return name[:-4] if all_cpu and name.endswith(":cpu") else name


def _lettered(backends: list[dict]) -> bool:
    all_cpu = all(c["name"].endswith(":cpu") for c in backends)
    return any(len(c["name"][:-4] if all_cpu else c["name"]) > CELL_WIDTH + 2 for c in backends)


def step_label(step: str) -> str:
    """A step's short name: a transfer by what it moves and where ("-> warp:cuda weights")."""
    if step.startswith("transfer "):
        what, _, where = step[len("transfer "):].partition(" ")
        return f"to {where.split('->')[-1].strip()}: {what.replace('rotations+weights', 'rot+w')}"
    return SHORT_STAGES.get(step, step)


def _columns_per_table(width: int, label_width: int) -> int:
    return max(1, (width - label_width - 4) // (CELL_WIDTH + PADDING))


def cost_tables(result: dict, width: int) -> list[Table]:
    """Per player (us), device median: a row a step, a column a backend (split to fit ``width``)."""
    backends = result["backends"]
    steps = merged_steps(backends)
    label_width = max(len("compile (s)"), *(len(step_label(s)) for s in steps))
    per = _columns_per_table(width, label_width)
    tables = []
    for start in range(0, len(backends), per):
        group = backends[start:start + per]
        t = Table(title="Per Player (us), device median" + (f" ({start // per + 1})" if len(backends) > per else ""),
                  title_justify="left")
        t.add_column("stage", no_wrap=True)
        for b in group:
            t.add_column(short_name(b, backends), justify="right", no_wrap=True)
        rows = {b["name"]: {s["stage"]: s for s in b["stages"]} for b in group}
        for step in steps:
            t.add_row(step_label(step), *[_fmt((rows[b["name"]].get(step) or {}).get("per_player_us")) for b in group])
        t.add_row("compile (s)", *[f"{b['compile_s']:.1f}" for b in group])
        tables.append(t)
    return tables


def legend(result: dict) -> Table | None:
    """Which column a letter is, where the columns go by letters."""
    backends = result["backends"]
    if not _lettered(backends):
        return None
    t = Table(show_header=False, box=None, padding=(0, 1))
    t.add_column("letter", no_wrap=True)
    t.add_column("column", no_wrap=True)
    for b in backends:
        t.add_row(short_name(b, backends), b["name"])
    return t


def how_measured(result: dict) -> str:
    """The columns' precision and timer, grouped (the cost tables' headers are too short for them)."""
    groups: dict[str, list[str]] = {}
    for b in result["backends"]:
        timers = {s.get("timer") for s in b["stages"] if s["stage"] == "frame"}
        timer = TIMER_WORDS.get(next(iter(timers), ""), "")
        key = "/".join(dict.fromkeys(b["precision"].values())) + (f", {timer}" if timer else "")
        groups.setdefault(key, []).append(short_name(b, result["backends"]))
    return "\n".join(f"{', '.join(names)}: {key}" for key, names in groups.items())


def _folded(t: Table, label: str, values: dict[str, str]) -> None:
    """One row where every column shows the same text ("(all)"), else a row a group of
    columns that agree."""
    groups: dict[str, list[str]] = {}
    for name, value in values.items():
        groups.setdefault(value, []).append(name)
    label = escape(label)  # allocation names end in "[warp:cuda]": text, not rich markup
    if len(groups) == 1:
        t.add_row(label, escape(next(iter(groups))) + (" (all)" if len(values) > 1 else ""))
        return
    t.add_row(label, "")
    for value, names in groups.items():
        t.add_row(f"  {', '.join(names)}", escape(value))


def facts_table(result: dict, width: int) -> Table:
    """The accuracy and the allocations, folded (see the module docstring)."""
    backends = result["backends"]
    t = Table(title="accuracy and memory", title_justify="left", show_header=False)
    t.add_column("figure", no_wrap=True)
    t.add_column("value", justify="right", no_wrap=True)
    names = {b["name"]: short_name(b, backends) for b in backends}
    acc = {b["name"]: dict(_split_rows(accuracy_rows(b))) for b in backends}
    labels = list(dict.fromkeys(label for cells in acc.values() for label in cells))
    for label in labels:
        _folded(t, _short_label(label), {names[n]: cells.get(label, "-") for n, cells in acc.items()})
    allocs = {b["name"]: {row[0]: (row[3] if not row[1] else f"{row[1]} x {row[2]} = {row[3]}")
                          for row in major_allocations(b)} for b in backends}
    for label in dict.fromkeys(k for cells in allocs.values() for k in cells):
        _folded(t, label.replace(" (per player)", "").replace(" (VQ codebook + indices)", ""),
                {names[n]: cells.get(label, "-") for n, cells in allocs.items()})
    _folded(t, "device memory (own delta)", {names[b["name"]]: device_memory_text(b) for b in backends})
    _folded(t, "buffers = memory model", {names[b["name"]]: _check(b) for b in backends})
    return t


SHORT_LABELS = {
    "test poses (whole held-out trajectories)": "test poses (held-out trajectories)",
    "vertex RMSE vs bake (mm) [95% CI]": "vertex RMSE mm [95% CI]",
    "vertex max vs bake (mm)": "vertex max mm",
    "normal map mean vs bake (deg) [95% CI]": "normal mean deg [95% CI]",
    "normal map max vs bake (deg)": "normal max deg",
    "vs float64 reference: vertex max (mm)": "vs float64: vertex max mm",
    "vs float64 reference: normal mean / max (deg)": "vs float64: normal mean/max deg",
}


def _check(b: dict) -> str:
    """The memory check, short: which buffers disagree is in the wide layout and the JSON."""
    text = memory_check_text(b)
    return text if text == "yes" else f"NO ({text.count(',') + 1} buffers)"


def _split_rows(rows: list[list[str]]) -> list[list[str]]:
    """A "RMSE / mean" row of one pose source as two rows, each short enough for 80 columns."""
    out = []
    for label, value in rows:
        if label.endswith(": vertex RMSE / normal mean") and " mm / " in value:
            rmse, mean = value.split(" mm / ", 1)
            head = label.replace(": vertex RMSE / normal mean", "").strip()
            out += [[f"{head}: RMSE mm", rmse], [f"{head}: normal mean deg", mean.removesuffix(" deg")]]
        else:
            out.append([label, value])
    return out


def _short_label(label: str) -> str:
    if label in SHORT_LABELS:
        return SHORT_LABELS[label]
    if label.startswith("dynamic: ") and label.endswith("vertex RMSE (mm) [95% CI]"):
        return "dynamic: vertex RMSE mm [95% CI]"
    if label.startswith("dynamic: stateless"):
        return "dynamic: stateless mm; ratio"
    if label.startswith("normal mean over ") and " at decay " in label:  # the temporal filter's row
        decay = label.split(" at decay ", 1)[1].split(" ", 1)[0]
        return f"temporal: normal mean deg, decay {decay} (0)"
    return label
