"""The report of `swishbench compare` and `swishbench gate`: a terminal table and a
Markdown one fit for a pull-request comment."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table

from swishbench.harness.report.tables import markdown_table
from swishbench.harness.stats.compare import Comparison

VERDICT_MARK = {"slower": "SLOWER", "faster": "faster", "unchanged": "unchanged", "not slower": "not slower",
                "undecided": "UNDECIDED", "not judged": "NOT JUDGED"}


def headline(cmp: Comparison) -> str:
    """The report's first line: what the exit code says, and why where it could not judge."""
    n = len(cmp.regressions)
    if n:
        return f"FAIL: {n} regression(s) beyond the threshold"
    if not cmp.decided:
        return f"COULD NOT JUDGE: {cmp.why_not_judged()}"
    return "pass: every step judged, no regression beyond the threshold"


def markdown(cmp: Comparison, title: str = "swishbench compare", method: str | None = None) -> str:
    """A report fit for a pull-request comment; ``method``: how the samples were taken."""
    lines = [f"## {title}", "", f"**{headline(cmp)}** (threshold {100 * cmp.threshold:g}% speed; familywise alpha "
             f"{cmp.alpha:g} over {cmp.tests} intervals; accuracy tolerances per figure)."]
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
        why = "" if s.verdict in ("slower", "unchanged", "faster") else s.why
        rows.append([s.column, s.step, s.statistic, f"{s.base_median_us:.4g}", f"{s.new_median_us:.4g}",
                     f"{s.ratio:.3f}{ci}", p, v, why])
    level = next((s.confidence for s in cmp.steps if s.confidence), 0.95)
    lines += ["", markdown_table(["column", "step", "statistic", "base median (us)", "new median (us)",
                                  f"ratio [{100 * level:.3g}% CI]", "p", "verdict", "why"], rows)]
    if cmp.accuracy:
        rows = [[a["column"], a["figure"], f"{a['base']:.4g}", f"{a['new']:.4g}", f"{a['delta']:+.3g}",
                 f"{a['tolerance']:g}", a["verdict"] + (f" (accepted: {a['accepted']})" if a.get("accepted") else "")]
                for a in cmp.accuracy]
        lines += ["", markdown_table(["column", "accuracy figure", "base", "new", "change", "tolerance", "verdict"], rows)]
    return "\n".join(lines) + "\n"


def terminal(cmp: Comparison):
    t = Table(title=f"new / base per step (threshold {100 * cmp.threshold:g}%, familywise alpha {cmp.alpha:g} "
                    f"over {cmp.tests} intervals)", title_justify="left")
    for h in ("column", "step", "statistic", "ratio [CI]", "p", "verdict"):
        t.add_column(h, justify="right" if h in ("ratio [CI]", "p") else "left")
    for s in cmp.steps:
        ci = f" [{s.ci[0]:.2f}, {s.ci[1]:.2f}]" if s.ci else ""
        t.add_row(s.column, s.step, s.statistic, f"{s.ratio:.3f}{ci}",
                  f"{s.p_value:.2g}" if s.p_value is not None else "-",
                  VERDICT_MARK[s.verdict] + (" (accepted)" if s.accepted else ""))
    parts = [*[f"warning: {w}" for w in cmp.warnings], t]
    worse = [a for a in cmp.accuracy if a["verdict"] != "unchanged"]
    for a in worse:
        parts.append(f"accuracy {a['column']} {a['figure']}: {a['base']:.4g} -> {a['new']:.4g} ({a['verdict']}"
                     + (", accepted" if a.get("accepted") else "") + ")")
    parts.append(headline(cmp))
    return Group(*parts)
