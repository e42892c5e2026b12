"""The paper's two tables per backend, side by side, with accuracy; as rich tables for the
terminal and as Markdown. Wording follows Swish's slides: "Stage | Device | Per Player
(us)" and "Major Allocations | Single Alloc | Count | Total Alloc"."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table

from swishbench.backends.base import ALLOCATION_NAMES
from swishbench.harness.measure.memory_model import MAJOR, PAPER_ALLOCATIONS, PAPER_TOTAL, human_bytes
from swishbench.harness.report.tables import markdown_table
from swishbench.machine import cpu_label

STAGE_WORDS = {"upload": "Upload rotations", "inference": "Neural network inference",
               "dynamics": "Dynamics (secondary motion)", "deform": "Mesh deform",
               "select": "Select normal map", "unpack": "Unpack normal maps", "frame": "Whole frame (with upload)"}
TIMER_WORDS = {"cuda-events": "CUDA events, queue full", "wall": "wall clock"}
MAJOR_NAMES = tuple(ALLOCATION_NAMES[k] for k in MAJOR)
OPT_IN_NAMES = (ALLOCATION_NAMES["state"],)


def stage_label(step: str) -> str:
    return STAGE_WORDS.get(step, step)


def _fmt(v, digits=3):
    if v is None:
        return "-"
    return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:,.0f}"


def roofline_text(roof: dict | None) -> str:
    """'12% bw / 3% FLOPs, floor 4.1 us' or why the fractions are not a result."""
    if not roof:
        return "-"
    if not roof.get("valid", True):
        return "over peak: count or peak wrong"
    comp = roof.get("compute_fraction")
    text = f"{100 * roof['bandwidth_fraction']:.1f}% bw {roof['working_set']}"
    text += f" / {100 * comp:.1f}% {roof['precision']} FLOPs" if comp is not None else ""
    if roof.get("floor_us") is not None:
        text += f", floor {_fmt(roof['floor_us'])} us ({roof['launches']} launches)"
    return text


def stage_rows(b: dict) -> list[list[str]]:
    rows = []
    for s in b["stages"]:
        latency = _fmt(s.get("latency_median_us")) if "latency_median_us" in s else "-"
        rows.append([stage_label(s["stage"]), s["device"], s.get("mode", "-"), s.get("timer", "-"),
                     _fmt(s["per_player_us"]), _fmt(s["thread_per_player_us"]), _fmt(s.get("process_per_player_us")),
                     _fmt(s["median_us"]), _fmt(s["iqr_us"]), _fmt(s["p95_us"]), latency,
                     roofline_text(s.get("roofline"))])
    return rows


STAGE_HEADER = ["Stage", "Device", "Mode", "Timer", "Per Player (us)", "issuing thread CPU / player (us)",
                "process CPU / player (us)", "median (us)", "IQR (us)", "p95 (us)", "latency from idle (us)",
                "roofline"]
ALLOC_HEADER = ["Major Allocations", "Single Alloc", "Count", "Total Alloc"]


def major_allocations(b: dict) -> list[list[str]]:
    """The tracked allocations whose names are the paper's three rows, and their total."""
    rows, total = [], 0
    for a in b["allocations"]:
        if a["name"].split(" [")[0] in MAJOR_NAMES:
            rows.append([a["name"], human_bytes(a["single_bytes"]), str(a["count"]), human_bytes(a["total_bytes"])])
            total += a["total_bytes"]
    rows.append(["Total", "", "", human_bytes(total)])
    shown = total
    for a in b["allocations"]:  # what a scene's opt-in adds per player (the dynamics state), where it has it
        if a["name"].split(" [")[0] in OPT_IN_NAMES:
            rows.append([a["name"], human_bytes(a["single_bytes"]), str(a["count"]), human_bytes(a["total_bytes"])])
            shown += a["total_bytes"]
    other = sum(a["total_bytes"] for a in b["allocations"]) - shown
    rows.append(["(all other tracked buffers)", "", "", human_bytes(other)])
    return rows


def _ci(v, ci, digits=3) -> str:
    if v is None:
        return "-"
    if not ci or any(c != c for c in ci):  # NaN: one pose
        return _fmt(v, digits)
    return f"{_fmt(v, digits)} [{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def accuracy_rows(b: dict) -> list[list[str]]:
    a = b.get("accuracy")
    if not a:
        return [["accuracy", "not measured"]]
    dev = a["reference_deviation"]
    rows = [
        ["test poses (whole held-out trajectories)", str(a["test_poses"])],
        ["vertex RMSE vs bake (mm) [95% CI]", _ci(a["vertex_rmse_mm"], a.get("vertex_rmse_ci_mm"))],
        ["vertex max vs bake (mm)", _fmt(a["vertex_max_mm"])],
        ["normal map mean vs bake (deg) [95% CI]", _ci(a["normal_mean_deg"], a.get("normal_mean_ci_deg"))],
        ["normal map max vs bake (deg)", _fmt(a.get("normal_max_deg"))],
    ]
    for source, f in (a.get("by_source") or {}).items():
        rows.append([f"  {source} poses ({f['poses']}): vertex RMSE / normal mean",
                     f"{_ci(f.get('vertex_rmse_mm'), f.get('vertex_rmse_ci_mm'))} mm / "
                     f"{_ci(f.get('normal_mean_deg'), f.get('normal_mean_ci_deg'))} deg"])
    t = a.get("temporal")
    if t:
        rows.append([f"normal mean over {t['animations']} test animations x {t['frames']} frames at decay "
                     f"{t['decay']:g} (decay 0) (deg)", f"{_fmt(t['normal_mean_deg'])} ({_fmt(t['normal_mean_decay0_deg'])})"])
    d = a.get("dynamic")
    if d:
        rows.append([f"dynamic: {d['animations']} held-out animations x {d['frames'] - d['skip_frames']} frames, "
                     "vertex RMSE (mm) [95% CI]", _ci(d["rmse_mm"], d.get("rmse_ci_mm"))])
        rows.append(["dynamic: stateless on the same frames (mm); ratio [95% CI]",
                     f"{_fmt(d['stateless_rmse_mm'])}; {_ci(d['ratio'], d.get('ratio_ci'), 3)}"])
    rows += [
        ["vs float64 reference: vertex max (mm)", _fmt(dev["vertex_max_mm"])],
        ["vs float64 reference: normal mean / max (deg)", f"{_fmt(dev['normal_mean_deg'])} / {_fmt(dev['normal_max_deg'])}"],
    ]
    return rows


def _table(title, header, rows, justify_from=2) -> Table:
    t = Table(title=title, title_justify="left")
    for i, h in enumerate(header):
        t.add_column(h, justify="right" if i >= justify_from else "left")
    for r in rows:
        t.add_row(*r)
    return t


def _column_title(b: dict) -> str:
    timers = {s.get("timer") for s in b["stages"] if s["stage"] == "frame"}
    timer = TIMER_WORDS.get(next(iter(timers), ""), "")
    return f"{b['name']}\n{'/'.join(dict.fromkeys(b['precision'].values()))}\n{timer}"


def _per_backend_table(title: str, first: str, backends: list[dict]) -> Table:
    t = Table(title=title, title_justify="left")
    t.add_column(first)
    for b in backends:
        t.add_column(_column_title(b), justify="right")
    return t


def _cost_cell(row: dict | None) -> str:
    if row is None:
        return "-"
    eager = " e" if row.get("mode") == "eager" else ""
    return f"{_fmt(row['per_player_us'])} ({_fmt(row['thread_per_player_us'])}){eager}"


def side_by_side(result: dict) -> list[Table]:
    """Swish's two tables and the accuracy, with one column per backend."""
    backends = result["backends"]
    steps = merged_steps(backends)
    stage = _per_backend_table("Runtime cost: Per Player (us), median device time (GPU: CUDA events with the queue "
                               "full; CPU: wall clock) (issuing thread's CPU time in brackets; e: eager launches, "
                               "else one CUDA graph or CPU code)", "Stage", backends)
    rows = {b["name"]: {s["stage"]: s for s in b["stages"]} for b in backends}
    for step in steps:
        stage.add_row(stage_label(step), *[_cost_cell(rows[b["name"]].get(step)) for b in backends])
    if any("latency_median_us" in s for b in backends for s in b["stages"]):
        stage.add_row("Whole frame latency from idle (wall)",
                      *[_fmt(rows[b["name"]]["frame"].get("latency_per_player_us")) for b in backends])
    stage.add_row("Whole frame: process CPU time",
                  *[_fmt(rows[b["name"]]["frame"].get("process_per_player_us")) for b in backends])
    stage.add_row("compile / warm-up (s)", *[f"{b['compile_s']:.2f} / {b['warmup_s']:.2f}" for b in backends])
    roof = _per_backend_table("Roofline: of the peak bandwidth (cache or DRAM working set) / of the peak FLOPs in the "
                              "stage's precision, and the launch floor", "Stage", backends)
    for step in steps:
        roof.add_row(stage_label(step), *[roofline_text((rows[b["name"]].get(step) or {}).get("roofline"))
                                          for b in backends])
    alloc = _per_backend_table("Major Allocations: Single Alloc x Count = Total Alloc (tracked by each backend)",
                               "Major Allocations", backends)
    present = {a["name"].split(" [")[0] for b in backends for a in b["allocations"]}
    for name in (*MAJOR_NAMES, *[n for n in OPT_IN_NAMES if n in present]):
        cells = []
        for b in backends:
            rows_ = [a for a in b["allocations"] if a["name"].split(" [")[0] == name]
            cells.append(" + ".join(f"{human_bytes(a['single_bytes'])} x {a['count']} = {human_bytes(a['total_bytes'])}"
                                    for a in rows_) or "-")
        alloc.add_row(name, *cells)
    alloc.add_row("Total (major)", *[next(r[3] for r in major_allocations(b) if r[0] == "Total") for b in backends])
    alloc.add_row("All tracked", *[human_bytes(sum(a["total_bytes"] for a in b["allocations"])) for b in backends])
    alloc.add_row("Device memory of the column (own delta)", *[device_memory_text(b) for b in backends])
    alloc.add_row("per-player buffers = memory model", *[memory_check_text(b) for b in backends])
    acc = _per_backend_table("Accuracy against the baked ground truth (test poses)", "figure", backends)
    cells = {b["name"]: dict(accuracy_rows(b)) for b in backends}
    labels = list(dict.fromkeys(label for b in backends for label in cells[b["name"]]))
    for label in labels:
        acc.add_row(label, *[cells[b["name"]].get(label, "-") for b in backends])
    tables = [stage, roof, alloc, acc]
    if result.get("cost_fit"):
        tables.insert(1, cost_fit_table(result))
    return tables


def merged_steps(backends: list[dict]) -> list[str]:
    """Every column's steps in frame order: a step one column has (a transfer) goes right
    after the step that precedes it in that column."""
    order: list[str] = []
    for b in backends:
        prev = None
        for s in b["stages"]:
            step = s["stage"]
            if step not in order:
                order.insert(order.index(prev) + 1 if prev in order else len(order), step)
            prev = step
    return order


def cost_fit_table(result: dict) -> Table:
    """Fixed cost a [us per frame] + marginal cost b [us per player] per step and column."""
    fits = result["cost_fit"]
    backends = result["backends"]
    counts = sorted({p["players"] for p in result.get("sweep", [])})
    t = _per_backend_table(f"Fixed + marginal cost: time = a (us) + b (us/player) x players, fitted over "
                           f"{', '.join(map(str, counts))} players (r^2)", "Stage", backends)
    by = {(f["backend"], f["stage"]): f for f in fits}
    for step in dict.fromkeys(f["stage"] for f in fits):
        cells = []
        for b in backends:
            f = by.get((b["name"], step))
            cells.append("-" if f is None else f"{_fmt(f['fixed_us'])} + {_fmt(f['per_player_us'])} P ({f['r2']:.3f})")
        t.add_row(stage_label(step), *cells)
    return t


def device_memory_text(b: dict) -> str:
    mem = b.get("device_memory")
    if not mem:
        return "-"
    text = human_bytes(max(0, mem["allocated"])) if "allocated" in mem else "?"
    if "untracked_bytes" in mem:
        text += f" ({human_bytes(max(0, mem['untracked_bytes']))} untracked)"
    if mem.get("torch_peak"):
        text += f", peak {human_bytes(mem['torch_peak'])}"
    return text


def memory_check_text(b: dict) -> str:
    bad = [c["name"] for c in b.get("memory_check", []) if not c["match"]]
    return "yes" if not bad else "NO: " + ", ".join(bad)




def terminal(result: dict, width: int | None = None):
    """A renderable: scene line, the backends side by side (or, where the terminal is too
    narrow for one column per backend, one block per backend), the memory model beside
    the paper's, the notes."""
    sc = result["scene"]
    head = f"scene {sc['name']}: {sc['players']} players, assets {', '.join(sc['assets'])}"
    notes = [f"{b['name']}: {b['notes']}" for b in result["backends"] if b.get("notes")]
    body = side_by_side(result)
    wide = width is None or all(_fits(t, width) for t in body)
    if not wide:
        from swishbench.harness.report import narrow

        key = narrow.legend(result)
        body = [*([key] if key else []), narrow.how_measured(result), *narrow.cost_tables(result, width),
                narrow.facts_table(result, width)]
    return Group(head, *body, memory_table(result, short=not wide), *notes)


def _fits(table: Table, width: int) -> bool:
    """Whether ``table`` renders at ``width`` without wrapping a cell (as many lines as unbounded)."""
    import io

    from rich.console import Console

    def lines(w):
        console = Console(width=w, file=io.StringIO(), color_system=None)
        with console.capture() as cap:
            console.print(table)
        return cap.get().count("\n")

    return lines(width) == lines(10_000)


def memory_table(result: dict, short: bool = False) -> Table:
    """The scene's memory model beside the paper's; ``short``: names without their
    parentheses (80 columns)."""
    mm = result["memory_model"]
    t = Table(title=f"Memory model of the scene ({mm['texture_format']} output, {mm['precision']}) beside Swish's",
              title_justify="left")
    for h in ("Major Allocations", "Single Alloc", "Count", "Total Alloc", "Swish (paper)"):
        t.add_column(h, justify="left" if h == "Major Allocations" else "right")
    for r in mm["rows"]:
        paper = PAPER_ALLOCATIONS.get(r["key"])
        ptxt = f"{human_bytes(paper[0])} x {paper[1]} = {human_bytes(paper[2])}" if paper else ""
        name = r["name"].split(" (")[0] if short else r["name"]
        t.add_row(name, human_bytes(r["single_bytes"]), str(r["count"]), human_bytes(r["total_bytes"]), ptxt)
    t.add_row("Total", "", "", human_bytes(mm["total_bytes"]), f"~{human_bytes(PAPER_TOTAL)}")
    return t


# ----------------------------------------------------------------------------- markdown
def markdown(result: dict) -> str:
    sc, m = result["scene"], result["machine"]
    gpu = ", ".join(g["name"] for g in m["gpu"]) if m.get("gpu") else "none"
    out = [f"# swishbench run: {sc['name']}", "",
           f"{sc['players']} players; assets {', '.join(sc['assets'])}. Machine: {cpu_label(m)}; "
           f"{m['usable_cores']} usable cores; GPU {gpu}; {result['created']}.", ""]
    for b in result["backends"]:
        over = b["timer_overhead_us"]
        out += [f"## {b['name']}", "", f"Precision {b['precision']} (compute: {b.get('compute_precision')}); compile "
                f"{b['compile_s']:.2f} s; warm-up {b['warmup_s']:.2f} s; timer overhead {over['median_us']:.3f} us a "
                f"call at {over.get('inner', 1)} calls a sample; device memory {device_memory_text(b)}."
                + (f" {b['notes']}." if b.get("notes") else ""), "",
                markdown_table(STAGE_HEADER, stage_rows(b)), "", markdown_table(ALLOC_HEADER, major_allocations(b)), "",
                markdown_table(["Accuracy", "value"], accuracy_rows(b)), ""]
    mm = result["memory_model"]
    out += ["## Memory model of the scene", "",
            markdown_table(ALLOC_HEADER, [[r["name"], human_bytes(r["single_bytes"]), str(r["count"]), human_bytes(r["total_bytes"])]
                               for r in mm["rows"]] + [["Total", "", "", human_bytes(mm["total_bytes"])]]), ""]
    return "\n".join(out)
