"""`swishbench compare`: two results of one scene, step by step, with intervals and verdicts."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out
from swishbench.cli.options import accepted_default, parse_threshold, write_text
from swishbench.errors import ConfigError

SIDE_HELP = ("a swishbench run JSON or pytest-benchmark JSON (one process), or a directory of run JSONs of one "
             "commit (one process each, e.g. a gate's --keep): the interval is then over processes")


def compare(
    base: Path = typer.Argument(..., help="the baseline: " + SIDE_HELP),
    new: Path = typer.Argument(..., help="the result to judge, of the same kind"),
    threshold: str = typer.Option("10%", "--threshold", help="smallest slowdown that fails, e.g. 10% or 0.1"),
    alpha: float = typer.Option(0.05, "--alpha", help="familywise error: split over every step compared"),
    stages: Optional[str] = typer.Option(None, "--stages", help="comma-separated steps to judge (default: all)"),
    process_spread: Optional[float] = typer.Option(None, "--process-spread", help="one file a side: the spread "
                                                   "between processes of one commit that you measured (e.g. 0.07); "
                                                   "without it such steps are not judged (exit 3)"),
    normalize: bool = typer.Option(False, "--normalize", help="divide ratios by the calibration workload's ratio "
                                                              "(CPU steps; a baseline from another day or machine)"),
    accepted: Optional[Path] = typer.Option(None, "--accepted", help="accepted regressions TOML (default: "
                                                                     "the package's accepted_regressions.toml)"),
    markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write a report fit for a PR comment"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the comparison as JSON"),
) -> None:
    """Per column and step: the ratio with its familywise interval and verdict. Exit 0 judged and no
    regression, 1 a regression, 3 could not judge (why is printed), 2 bad input."""
    from swishbench.harness.report import compare_report
    from swishbench.harness.stats import compare as cmp_mod

    t = parse_threshold(threshold)
    if not 0.0 < alpha < 1.0:
        raise ConfigError(f"--alpha: must be in (0, 1), got {alpha}")
    if process_spread is not None and not 0.0 <= process_spread < 10.0:
        raise ConfigError(f"--process-spread: a fraction like 0.07, got {process_spread}")
    a, b = load_side(base, "BASE"), load_side(new, "NEW")
    kinds = {r.kind for r in a + b}
    if len(kinds) > 1 and "pytest-benchmark" in kinds:
        raise ConfigError(f"{base} and {new} are of different kinds ({', '.join(sorted(kinds))}): compare one kind")
    scenes = {r.scene for r in a + b if r.scene}
    if len(scenes) > 1:
        raise ConfigError(f"{base} and {new} measured different scenes ({', '.join(sorted(scenes))}): compare one scene")
    result = cmp_mod.compare(a if len(a) > 1 else a[0], b if len(b) > 1 else b[0], t, alpha, normalize,
                             cmp_mod.load_accepted(accepted or accepted_default()),
                             steps=stages.split(",") if stages else None, process_spread=process_spread)
    out.print(compare_report.terminal(result))
    if markdown_path:
        write_text(markdown_path, compare_report.markdown(result), console)
    if json_path:
        json_path.write_text(json.dumps(result.as_dict(), indent=1) + "\n")
    raise typer.Exit(result.exit_code())


def load_side(path: Path, name: str) -> list:
    """One side's results: a file, or every run JSON of a directory (sorted by name)."""
    from swishbench.harness.records.reader import load

    if path.is_dir():
        files = sorted(p for p in path.glob("*.json"))
        if not files:
            raise ConfigError(f"{name} {path}: a directory with no .json result in it")
        return [load(p) for p in files]
    return [load(path)]
