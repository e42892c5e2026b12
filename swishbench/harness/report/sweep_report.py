"""A sweep's answers first (the budget queries), then its points with the Pareto-optimal
ones marked, per backend column; as rich tables, Markdown and scatter plots."""

from __future__ import annotations

from pathlib import Path

from rich.console import Group
from rich.table import Table

from swishbench.harness.measure.memory_model import human_bytes
from swishbench.harness.report.tables import markdown_table
from swishbench.machine import cpu_label

MARKS = {"cost_vertex": "V", "cost_normal": "N", "memory_normal": "M"}


def _fmt(v, digits=3):
    if v is None:
        return "-"
    return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:,.0f}"


def point_text(values: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items()) or "(scene as is)"


def budget_lines(result: dict) -> list[str]:
    rows = {(r["point"], r["backend"]): r for r in result["rows"]}
    lines = []
    for q in result["budgets"]:
        head = f"{q['backend']}: {q['query']} {q['budget']:g} {q['unit']}: "
        if q["point"] is None:
            lines.append(head + "no point meets it (see the table for the nearest ones)")
            continue
        r = rows[(q["point"], q["backend"])]
        lines.append(head + f"{point_text(r['values'])} -> frame {_fmt(r['frame_per_player_us'])} us/player, "
                     f"vertex RMSE {_fmt(r['vertex_rmse_mm'])} mm, normal {_fmt(r['normal_mean_deg'])} deg, "
                     f"memory {human_bytes(r['memory_bytes'])}")
    return lines


HEADER = ["point", "dtype", "us/player", "IQR", "RMSE mm", "max mm", "normal deg", "memory", "front"]
MODEL_HEADER = ["point", "explained variance", "PCA floor mm", "VQ ratio vs BC5", "model"]
DTYPE_SHORT = {"float64": "f64", "float32": "f32", "float16": "f16", "bfloat16": "bf16"}
SHORT = {"components": "K", "database_size": "db", "vq_codebook": "cb", "vq_block": "blk",
         "hidden_width": "w", "hidden_depth": "d", "texture": "tex", "decay": "decay", "players": "P"}


def short_point(values: dict) -> str:
    """The point's values without its precision (a column of its own), in short names
    (K32 db64 cb256)."""
    return " ".join(f"{SHORT.get(k, k + '=')}{v}" for k, v in values.items() if k != "precision") or "-"


def column_rows(result: dict, backend: str) -> list[list[str]]:
    out = []
    for r in result["rows"]:
        if r["backend"] != backend:
            continue
        if r.get("skipped"):  # summarised under the table
            continue
        marks = "".join(m for k, m in MARKS.items() if (r.get("pareto") or {}).get(k))
        out.append([short_point(r["values"]), "/".join(dict.fromkeys(DTYPE_SHORT.get(d, d) for d in r["precision"].values())),
                    _fmt(r["frame_per_player_us"]), _fmt(r["frame_iqr_per_player_us"], 2),
                    _fmt(r["vertex_rmse_mm"]), _fmt(r["vertex_max_mm"]), _fmt(r["normal_mean_deg"]),
                    human_bytes(r["memory_bytes"]), marks])
    return out


def skipped_text(result: dict, backend: str) -> str:
    """'sat out: 8 points (no float16, bfloat16 on numba)'."""
    rows = [r for r in result["rows"] if r["backend"] == backend and r.get("skipped")]
    if not rows:
        return ""
    why = sorted(set(r["skipped"] for r in rows))
    return f"  {backend} sat out {len(rows)} point(s): " + "; ".join(why)


def model_rows(result: dict) -> list[list[str]]:
    """One row per distinct model setting (the model's figures do not depend on the column)."""
    seen, out = set(), []
    for r in result["rows"]:
        if r.get("skipped"):
            continue
        key = short_point({k: v for k, v in r["values"].items() if k not in ("decay", "players")})
        if key in seen:
            continue
        seen.add(key)
        m = r["model"]
        out.append([key, f"{100 * m['explained_variance']:.2f}%", _fmt(m.get("pca_truncation_rmse_mm")),
                    _fmt(m["vq_ratio_vs_bc5"]),
                    "cached" if m["cached"] else "trained now"])
    return out


def terminal(result: dict):
    sc = result["scene"]
    m = result["models"]
    head = (f"sweep of {sc['name']} ({sc['players']} players): {len(result['points'])} points x "
            f"{len(result['fronts'])} columns over {', '.join(result['axes'])}; models: {m['trained']} trained now, "
            f"{m['cached']} cached" + (" (nothing re-trained)" if m["trained"] == 0 else ""))
    parts = [head]
    if result["budgets"]:
        parts += ["Budget answers:"] + ["  " + line for line in budget_lines(result)]
    parts.append("Front marks: V cost vs vertex error, N cost vs normal error, M memory vs normal error.")
    for backend in result["fronts"]:
        t = Table(title=backend, title_justify="left")
        for i, h in enumerate(HEADER):
            t.add_column(h, justify="left" if i < 2 else "right")
        for row in column_rows(result, backend):
            t.add_row(*row)
        parts.append(t)
        sat = skipped_text(result, backend)
        if sat:
            parts.append(sat)
    t = Table(title="Models", title_justify="left")
    for i, h in enumerate(MODEL_HEADER):
        t.add_column(h, justify="left" if i == 0 else "right")
    for row in model_rows(result):
        t.add_row(*row)
    parts.append(t)
    return Group(*parts)


def markdown(result: dict) -> str:
    sc, m = result["scene"], result["machine"]
    gpu = ", ".join(g["name"] for g in m["gpu"]) if m.get("gpu") else "none"
    out = [f"# swishbench sweep: {sc['name']}", "",
           f"{len(result['points'])} points over {', '.join(result['axes'])}; {sc['players']} players. Machine: "
           f"{cpu_label(m)}; {m['usable_cores']} usable cores; GPU {gpu}; {result['created']}.", ""]
    if result["budgets"]:
        out += ["## Budget answers", ""] + [f"- {line}" for line in budget_lines(result)] + [""]
    out += ["Front marks: V cost vs vertex error, N cost vs normal error, M memory vs normal error.", ""]
    for backend in result["fronts"]:
        out += [f"## {backend}", "", markdown_table(HEADER, column_rows(result, backend)), ""]
        sat = skipped_text(result, backend)
        out += [sat.strip(), ""] if sat else []
    out += ["## Models", "", markdown_table(MODEL_HEADER, model_rows(result)), ""]
    return "\n".join(out)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _scatter(plt, result: dict, cost: str, error: str, front: str, xlabel: str, ylabel: str, path: Path,
             xscale="log") -> Path:
    fig, ax = plt.subplots(figsize=(7.2, 4.8))
    rows = [r for r in result["rows"] if not r.get("skipped") and r.get(cost) is not None and r.get(error) is not None]
    for name in dict.fromkeys(r["backend"] for r in rows):
        mine = [r for r in rows if r["backend"] == name]
        pts = ax.scatter([r[cost] for r in mine], [r[error] for r in mine], s=18, alpha=0.6, label=name)
        on = sorted((r[cost], r[error]) for r in mine if (r.get("pareto") or {}).get(front))
        if on:
            xs, ys = zip(*on)
            ax.step(xs, ys, where="post", color=pts.get_facecolor()[0], linewidth=1.5)
            ax.scatter(xs, ys, s=40, facecolors="none", edgecolors=pts.get_facecolor()[0])
    ax.set_xscale(xscale)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{result['scene']['name']}: {ylabel} against {xlabel} (line: Pareto front)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_plots(result: dict, directory: Path) -> list[Path]:
    plt = _pyplot()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = [_scatter(plt, result, "frame_per_player_us", "vertex_rmse_mm", "cost_vertex",
                    "frame cost per player (us, median)", "vertex RMSE vs bake (mm)", directory / "cost_vertex.png")]
    if any(r.get("normal_mean_deg") is not None for r in result["rows"]):
        out.append(_scatter(plt, result, "memory_bytes", "normal_mean_deg", "memory_normal",
                            "major allocations (bytes)", "normal-map mean error (deg)", directory / "memory_normal.png"))
        out.append(_scatter(plt, result, "frame_per_player_us", "normal_mean_deg", "cost_normal",
                            "frame cost per player (us, median)", "normal-map mean error (deg)",
                            directory / "cost_normal.png"))
    return out

