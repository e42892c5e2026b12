"""A series over commits as a terminal table (with a sparkline) and as a PNG, steps marked."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from rich.table import Table

SPARK = "▁▂▃▄▅▆▇█"


def _display(series, value: float, players) -> float:
    """What a point shows: us per player for a step's time (paper-style), else the figure."""
    return value / players if series.unit == "us" and players else value


def unit_label(series) -> str:
    return "us/player" if series.per_player() else series.unit


def sparkline(values: list[float]) -> str:
    v = np.asarray(values, dtype=np.float64)
    if not len(v) or not np.all(np.isfinite(v)):
        return ""
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return SPARK[3] * len(v)
    return "".join(SPARK[int(round((x - lo) / (hi - lo) * (len(SPARK) - 1)))] for x in v)


def series_table(series, steps, note: str = "") -> Table:
    """One row a commit: its runs, median, interval of its (first) point, and the step found there
    (``note``: how the steps were searched)."""
    at = {s.commit: s for s in steps}
    commits, values = series.by_commit()
    players = {p.commit or f"record {p.record_id}": p.players for p in series.points}
    first = {}
    for p in series.points:
        first.setdefault(p.commit or f"record {p.record_id}", p)
    medians = [_display(series, float(np.median(v)), players[c]) for c, v in zip(commits, values)]
    table = Table(title=f"{series.scene} · {series.column} · {series.step} · {series.metric} "
                        f"[{unit_label(series)}]  {sparkline(medians)}",
                  caption=f"machine: {series.machine}; " + (
                      f"{len(steps)} step(s): " + ", ".join(f"{s.commit[:10]} x{s.ratio:.3f} "
                                                           f"[{s.lo:.3f}, {s.hi:.3f}]" for s in steps)
                      if steps else "no step found") + (f"; {note}" if note else ""))
    for col in ("commit", "date", "runs", unit_label(series), "interval (first run)", "step"):
        table.add_column(col, justify="right" if col in ("runs",) else "left")
    for c, v, m in zip(commits, values, medians):
        p = first[c]
        ci = (f"[{_display(series, p.lo, p.players):.4g}, {_display(series, p.hi, p.players):.4g}]"
              if p.lo is not None and p.hi is not None else "")
        s = at.get(c)
        mark = f"[bold red]x{s.ratio:.3f} [{s.lo:.3f}, {s.hi:.3f}][/]" if s else ""
        table.add_row(c[:10], (p.when or "")[:19], str(len(v)), f"{m:.4g}", ci, mark)
    return table


def write_plots(series_steps, directory: Path) -> list[Path]:
    """A PNG a series of ``(series, its steps)``: its points over commits, the per-commit
    median, the steps as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for s, steps in series_steps:
        commits, values = s.by_commit()
        players = {p.commit or f"record {p.record_id}": p.players for p in s.points}
        fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(commits)), 3.5))
        for i, (c, v) in enumerate(zip(commits, values)):
            ax.plot([i] * len(v), [_display(s, x, players[c]) for x in v], ".", color="tab:blue", alpha=0.5)
        ax.plot(range(len(commits)), [_display(s, float(np.median(v)), players[c]) for c, v in zip(commits, values)],
                "-", color="tab:blue")
        for st in steps:
            ax.axvline(st.index - 0.5, color="tab:red", ls="--")
            ax.annotate(f"x{st.ratio:.3f}", (st.index - 0.5, ax.get_ylim()[1]), color="tab:red", fontsize=8,
                        va="top")
        ax.set_xticks(range(len(commits)), [c[:7] for c in commits], rotation=90, fontsize=7)
        ax.set_ylabel(unit_label(s))
        ax.set_title(f"{s.scene} {s.column} {s.step} ({s.machine})", fontsize=8)
        fig.tight_layout()
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{s.scene}-{s.column}-{s.step}-{s.metric}-{s.machine}")[:150]
        path = directory / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def records_table(rows: list[dict]) -> str:
    """The figures of record as one Markdown table: each figure with its commit, machine and
    date (``rows``: dicts of scene, column, players, frame_us, frame_lo, frame_hi,
    vertex_rmse_mm, commit, dirty, date, machine, source)."""
    from swishbench.harness.report.tables import markdown_table

    def num(v, digits=4):
        return "" if v is None else f"{v:.{digits}g}"

    body = []
    for r in rows:
        frame = num(r["frame_us"])
        if r.get("frame_lo") is not None and r.get("frame_hi") is not None:
            frame += f" [{num(r['frame_lo'])}, {num(r['frame_hi'])}]"
        commit = (r["commit"] or "?")[:10] + (" (dirty)" if r.get("dirty") else "")
        body.append([r["scene"], r["column"], str(r["players"]), frame, num(r.get("vertex_rmse_mm"), 3),
                     f"`{commit}`", (r["date"] or "")[:10], r["machine"], f"`{r['source']}`"])
    return markdown_table(["scene", "column", "players", "frame us/player [95 % CI of the median]",
                           "vertex RMSE mm", "commit", "date", "machine", "record"], body)
