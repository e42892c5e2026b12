"""The report of `swishbench compare` and `swishbench gate`: a terminal table and a
Markdown one fit for a pull-request comment."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table

from swishbench.harness.report.tables import markdown_table
from swishbench.harness.stats.compare import Comparison

VERDICT_MARK = {"slower": "SLOWER", "faster": "faster", "unchanged": "unchanged", "inconclusive": "inconclusive"}


def markdown(cmp: Comparison, title: str = "swishbench compare", method: str | None = None) -> str:
    """A report fit for a pull-request comment; ``method``: how the samples were taken."""
    regress = cmp.regressions
    lines = [f"## {title}", "",
             f"**{'FAIL' if regress else 'pass'}**: {len(regress)} regression(s) beyond the threshold "
             f"({100 * cmp.threshold:g}% speed, alpha {cmp.alpha:g}; accuracy tolerances per figure)."]
    if method:
        lines.append(method)
    if cmp.normalized_by:
        lines.append(f"Ratios normalised by the calibration workload (new / base = {cmp.normalized_by:.3f}).")
    lines += [f"> {w}" for w in cmp.warnings]
    rows = []
    for s in cmp.steps:
        ci = f" [{s.ci[0]:.3f}, {s.ci[1]:.3f}]" if s.ci else ""
        p = f"{s.p_value:.2g}" if s.p_value is not None else "-"
        v = VERDICT_MARK[s.verdict] + (f" (accepted: {s.accepted})" if s.accepted else "")
        rows.append([s.column, s.step, f"{s.base_median_us:.4g}", f"{s.new_median_us:.4g}", f"{s.ratio:.3f}{ci}", p, v])
    lines += ["", markdown_table(["column", "step", "base median (us)", "new median (us)", "ratio [95% CI]", "p",
                                  "verdict"], rows)]
    if cmp.accuracy:
        rows = [[a["column"], a["figure"], f"{a['base']:.4g}", f"{a['new']:.4g}", f"{a['delta']:+.3g}",
                 f"{a['tolerance']:g}", a["verdict"] + (f" (accepted: {a['accepted']})" if a.get("accepted") else "")]
                for a in cmp.accuracy]
        lines += ["", markdown_table(["column", "accuracy figure", "base", "new", "change", "tolerance", "verdict"], rows)]
    return "\n".join(lines) + "\n"


def terminal(cmp: Comparison):
    t = Table(title=f"new / base per step (threshold {100 * cmp.threshold:g}%, alpha {cmp.alpha:g})",
              title_justify="left")
    for h in ("column", "step", "ratio [95% CI]", "p", "verdict"):
        t.add_column(h, justify="right" if h in ("ratio [95% CI]", "p") else "left")
    for s in cmp.steps:
        ci = f" [{s.ci[0]:.2f}, {s.ci[1]:.2f}]" if s.ci else ""
        t.add_row(s.column, s.step, f"{s.ratio:.3f}{ci}", f"{s.p_value:.2g}" if s.p_value is not None else "-",
                  VERDICT_MARK[s.verdict] + (" (accepted)" if s.accepted else ""))
    parts = [*[f"warning: {w}" for w in cmp.warnings], t]
    worse = [a for a in cmp.accuracy if a["verdict"] != "unchanged"]
    for a in worse:
        parts.append(f"accuracy {a['column']} {a['figure']}: {a['base']:.4g} -> {a['new']:.4g} ({a['verdict']}"
                     + (", accepted" if a.get("accepted") else "") + ")")
    n = len(cmp.regressions)
    parts.append(f"{n} regression(s) beyond the threshold" if n else "no regression beyond the threshold")
    return Group(*parts)
