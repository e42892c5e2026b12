"""The stability map of `swishbench stress`: one table per backend (its dtypes as
columns, the cases as rows), then the cells that break the defined behaviour."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table

from swishbench.harness.measure.dtype_bounds import BOUNDS, disagreements


def cell_text(c: dict) -> str:
    """'ok 1e-3mm 0.01d' (largest deviation from float64: positions, normals); refusals and
    failures by name; '!' where a per-dtype bound is broken."""
    status = c.get("status", "?")
    if status != "ok":
        return status
    mark = " !" if c.get("within_bounds") is False else ""
    return f"{c['positions_mm']:.2g}mm {c['normals_deg']:.2g}d{mark}"


def _backends(result: dict) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for label in result["targets"]:
        backend, device, dtype = label.split(":")
        out.setdefault(f"{backend}:{device}", []).append(dtype)
    return out


def terminal(result: dict):
    cells = {(c["case"], c["target"]): c for c in result["cells"]}
    parts = [f"stress map: {len(result['cases'])} cases x {len(result['targets'])} backend/dtypes "
             f"({result.get('source', '')}); cells: largest deviation from float64 (positions mm, normals deg)"]
    for where, dtypes in _backends(result).items():
        t = Table(title=where, title_justify="left")
        t.add_column("case")
        for dt in dtypes:
            t.add_column(dt, justify="right")
        for case in result["cases"]:
            t.add_row(case["name"], *[cell_text(cells.get((case["name"], f"{where}:{dt}"), {})) for dt in dtypes])
        parts.append(t)
    bad = disagreements(result)
    parts.append("defined behaviour held in every cell" if not bad else
                 f"{len(bad)} cell(s) break the defined behaviour: " +
                 "; ".join(f"{c['case']} on {c['target']}: {c.get('status')}"
                           + (f" over {', '.join(c['over_bounds'])}" if c.get("over_bounds") else "") for c in bad))
    bounds = Table(title="Per-dtype bounds at ordinary poses (largest deviation from float64)", title_justify="left")
    for h in ("dtype", "positions mm", "normals deg", "textures deg", "weights (relative)"):
        bounds.add_column(h, justify="right" if h != "dtype" else "left")
    for dt, b in BOUNDS.items():
        bounds.add_row(dt, f"{b['positions_mm']:g}", f"{b['normals_deg']:g}", f"{b['textures_deg']:g}",
                       f"{b['weights_rel']:g}")
    parts.append(bounds)
    if result.get("rss_peak_bytes"):
        cells = [c for c in result["cells"] if c.get("rss_peak_bytes")]
        top = max(cells, key=lambda c: c["rss_peak_bytes"], default=None)
        where = f"; the largest cell: {top['case']} on {top['target']}" if top else ""
        parts.append(f"peak resident memory of the run: {result['rss_peak_bytes'] / 2**30:.2f} GiB "
                     f"(each cell's runtime freed before the next; the float64 check a chunk of players at a time{where})")
    return Group(*parts)
