"""`swishbench compare`: two results of one scene, step by step, with intervals and verdicts."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out
from swishbench.cli.options import accepted_default, parse_threshold, write_text
from swishbench.errors import ConfigError


def compare(
    base: Path = typer.Argument(..., help="the baseline: swishbench run JSON or pytest-benchmark JSON"),
    new: Path = typer.Argument(..., help="the result to judge, of the same kind"),
    threshold: str = typer.Option("10%", "--threshold", help="smallest slowdown that fails, e.g. 10% or 0.1"),
    alpha: float = typer.Option(0.01, "--alpha", help="significance of the Mann-Whitney test"),
    normalize: bool = typer.Option(False, "--normalize", help="divide ratios by the calibration workload's ratio "
                                                              "(a baseline from another day or machine)"),
    accepted: Optional[Path] = typer.Option(None, "--accepted", help="accepted regressions TOML (default: "
                                                                     "the package's accepted_regressions.toml)"),
    markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write a report fit for a PR comment"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the comparison as JSON"),
) -> None:
    """Per column and step: ratio of medians with its 95% interval, p-value and verdict; exit 1 on a regression."""
    from swishbench.harness.records.reader import load
    from swishbench.harness.report import compare_report
    from swishbench.harness.stats import compare as cmp_mod

    t = parse_threshold(threshold)
    if not 0.0 < alpha < 1.0:
        raise ConfigError(f"--alpha: must be in (0, 1), got {alpha}")
    a, b = load(base), load(new)
    if a.kind != b.kind and "pytest-benchmark" in (a.kind, b.kind):
        raise ConfigError(f"{base} is {a.kind} and {new} is {b.kind}: compare results of one kind")
    if a.scene and b.scene and a.scene != b.scene:
        raise ConfigError(f"{base} measured scene '{a.scene}', {new} scene '{b.scene}': compare one scene")
    result = cmp_mod.compare(a, b, t, alpha, normalize, cmp_mod.load_accepted(accepted or accepted_default()))
    out.print(compare_report.terminal(result))
    if markdown_path:
        write_text(markdown_path, compare_report.markdown(result), console)
    if json_path:
        json_path.write_text(json.dumps(result.as_dict(), indent=1) + "\n")
    raise typer.Exit(result.exit_code())
