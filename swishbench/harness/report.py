"""The paper's two tables per backend, side by side, with accuracy; as rich tables for the
terminal and as Markdown. Wording follows Swish's slides: "Stage | Device | Per Player
(us)" and "Major Allocations | Single Alloc | Count | Total Alloc"."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table

from swishbench.backends.base import ALLOCATION_NAMES
from swishbench.harness.memory import MAJOR, PAPER_ALLOCATIONS, PAPER_TOTAL, human_bytes

STAGE_WORDS = {"inference": "Neural network inference", "deform": "Mesh deform", "select": "Select normal map",
               "unpack": "Unpack normal maps", "frame": "Whole frame"}
MAJOR_NAMES = tuple(ALLOCATION_NAMES[k] for k in MAJOR)


def stage_label(step: str) -> str:
    return STAGE_WORDS.get(step, step)


def _fmt(v, digits=3):
    if v is None:
        return "-"
    return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:,.0f}"


def stage_rows(b: dict) -> list[list[str]]:
    rows = []
    for s in b["stages"]:
        roof = s.get("roofline") or {}
        frac = f"{100 * roof['bandwidth_fraction']:.1f}% / {100 * roof['compute_fraction']:.1f}%" if roof else "-"
        rows.append([stage_label(s["stage"]), s["device"], _fmt(s["per_player_us"]), _fmt(s["thread_per_player_us"]),
                     _fmt(s["median_us"]), _fmt(s["iqr_us"]), _fmt(s["p95_us"]), frac])
    return rows


STAGE_HEADER = ["Stage", "Device", "Per Player (us)", "CPU thread / player (us)", "median (us)", "IQR (us)",
                "p95 (us)", "of bandwidth / FLOPs"]
ALLOC_HEADER = ["Major Allocations", "Single Alloc", "Count", "Total Alloc"]


def major_allocations(b: dict) -> list[list[str]]:
    """The tracked allocations whose names are the paper's three rows, and their total."""
    rows, total = [], 0
    for a in b["allocations"]:
        if a["name"].split(" [")[0] in MAJOR_NAMES:
            rows.append([a["name"], human_bytes(a["single_bytes"]), str(a["count"]), human_bytes(a["total_bytes"])])
            total += a["total_bytes"]
    rows.append(["Total", "", "", human_bytes(total)])
    other = sum(a["total_bytes"] for a in b["allocations"]) - total
    rows.append(["(all other tracked buffers)", "", "", human_bytes(other)])
    return rows


def accuracy_rows(b: dict) -> list[list[str]]:
    a = b.get("accuracy")
    if not a:
        return [["accuracy", "not measured"]]
    dev = a["reference_deviation"]
    return [
        ["test poses", str(a["test_poses"])],
        ["vertex RMSE vs bake (mm)", _fmt(a["vertex_rmse_mm"])],
        ["vertex max vs bake (mm)", _fmt(a["vertex_max_mm"])],
        ["normal map mean vs bake (deg)", _fmt(a["normal_mean_deg"])],
        ["vs float64 reference: vertex max (mm)", _fmt(dev["vertex_max_mm"])],
        ["vs float64 reference: normal mean / max (deg)", f"{_fmt(dev['normal_mean_deg'])} / {_fmt(dev['normal_max_deg'])}"],
    ]


def _table(title, header, rows, justify_from=2) -> Table:
    t = Table(title=title, title_justify="left")
    for i, h in enumerate(header):
        t.add_column(h, justify="right" if i >= justify_from else "left")
    for r in rows:
        t.add_row(*r)
    return t


def _column_title(b: dict) -> str:
    return f"{b['name']}\n{'/'.join(dict.fromkeys(b['precision'].values()))}"


def _per_backend_table(title: str, first: str, backends: list[dict]) -> Table:
    t = Table(title=title, title_justify="left")
    t.add_column(first)
    for b in backends:
        t.add_column(_column_title(b), justify="right")
    return t


def side_by_side(result: dict) -> list[Table]:
    """Swish's two tables and the accuracy, with one column per backend."""
    backends = result["backends"]
    steps = list(dict.fromkeys(s["stage"] for b in backends for s in b["stages"]))
    stage = _per_backend_table("Runtime cost: Per Player (us), median (CPU thread time of the call in brackets)",
                               "Stage", backends)
    for step in steps:
        cells = []
        for b in backends:
            row = next((s for s in b["stages"] if s["stage"] == step), None)
            cells.append("-" if row is None else f"{_fmt(row['per_player_us'])} ({_fmt(row['thread_per_player_us'])})")
        stage.add_row(stage_label(step), *cells)
    stage.add_row("compile / warm-up (s)", *[f"{b['compile_s']:.2f} / {b['warmup_s']:.2f}" for b in backends])
    alloc = _per_backend_table("Major Allocations: Single Alloc x Count = Total Alloc (tracked by each backend)",
                               "Major Allocations", backends)
    for name in MAJOR_NAMES:
        cells = []
        for b in backends:
            rows = [a for a in b["allocations"] if a["name"].split(" [")[0] == name]
            cells.append(" + ".join(f"{human_bytes(a['single_bytes'])} x {a['count']} = {human_bytes(a['total_bytes'])}"
                                    for a in rows) or "-")
        alloc.add_row(name, *cells)
    alloc.add_row("Total (major)", *[major_allocations(b)[-2][3] for b in backends])
    alloc.add_row("All tracked", *[human_bytes(sum(a["total_bytes"] for a in b["allocations"])) for b in backends])
    alloc.add_row("per-player buffers = memory model", *[memory_check_text(b) for b in backends])
    acc = _per_backend_table("Accuracy against the baked ground truth (test poses)", "figure", backends)
    labels = [r[0] for r in accuracy_rows(next((b for b in backends if b.get("accuracy")), backends[0]))]
    for i, label in enumerate(labels):
        acc.add_row(label, *[(accuracy_rows(b)[i][1] if b.get("accuracy") else "-") for b in backends])
    return [stage, alloc, acc]


def memory_check_text(b: dict) -> str:
    bad = [c["name"] for c in b.get("memory_check", []) if not c["match"]]
    return "yes" if not bad else "NO: " + ", ".join(bad)


def terminal(result: dict):
    """A renderable: scene line, the backends side by side, the memory model and the paper."""
    sc = result["scene"]
    head = f"scene {sc['name']}: {sc['players']} players, assets {', '.join(sc['assets'])}"
    notes = [f"{b['name']}: {b['notes']}" for b in result["backends"] if b.get("notes")]
    return Group(head, *side_by_side(result), memory_table(result), *notes)


def memory_table(result: dict) -> Table:
    mm = result["memory_model"]
    t = Table(title=f"Memory model of the scene ({mm['texture_format']} output, {mm['precision']}) beside Swish's",
              title_justify="left")
    for h in ("Major Allocations", "Single Alloc", "Count", "Total Alloc", "Swish (paper)"):
        t.add_column(h, justify="left" if h == "Major Allocations" else "right")
    for r in mm["rows"]:
        paper = PAPER_ALLOCATIONS.get(r["key"])
        ptxt = f"{human_bytes(paper[0])} x {paper[1]} = {human_bytes(paper[2])}" if paper else ""
        t.add_row(r["name"], human_bytes(r["single_bytes"]), str(r["count"]), human_bytes(r["total_bytes"]), ptxt)
    t.add_row("Total", "", "", human_bytes(mm["total_bytes"]), f"~{human_bytes(PAPER_TOTAL)}")
    return t


# ----------------------------------------------------------------------------- markdown
def _md(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(result: dict) -> str:
    sc, m = result["scene"], result["machine"]
    gpu = ", ".join(g["name"] for g in m["gpu"]) if m.get("gpu") else "none"
    out = [f"# swishbench run: {sc['name']}", "",
           f"{sc['players']} players; assets {', '.join(sc['assets'])}. Machine: {m['cpu']} "
           f"({m['usable_cores']} usable cores), GPU {gpu}; {result['created']}.", ""]
    for b in result["backends"]:
        out += [f"## {b['name']}", "", f"Precision {b['precision']}; compile {b['compile_s']:.2f} s; warm-up "
                f"{b['warmup_s']:.2f} s; timer overhead {b['timer_overhead_us']['median_us']:.2f} us."
                + (f" {b['notes']}." if b.get("notes") else ""), "",
                _md(STAGE_HEADER, stage_rows(b)), "", _md(ALLOC_HEADER, major_allocations(b)), "",
                _md(["Accuracy", "value"], accuracy_rows(b)), ""]
    mm = result["memory_model"]
    out += ["## Memory model of the scene", "",
            _md(ALLOC_HEADER, [[r["name"], human_bytes(r["single_bytes"]), str(r["count"]), human_bytes(r["total_bytes"])]
                               for r in mm["rows"]] + [["Total", "", "", human_bytes(mm["total_bytes"])]]), ""]
    return "\n".join(out)
