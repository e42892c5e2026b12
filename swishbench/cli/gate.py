"""`swishbench gate`: base and head measured interleaved on this machine; exit 1 on a regression."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out, progress_bar
from swishbench.cli.options import accepted_default, parse_threshold, scene_columns, write_text
from swishbench.cli.run import COLUMNS_HELP
from swishbench.errors import ConfigError
from swishbench.thread_env import apply_thread_env


def gate(
    scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (default: the shipped gate.toml)"),
    base: str = typer.Option(..., "--base", help="the base revision, e.g. HEAD~1 or main"),
    threshold: str = typer.Option("10%", "--threshold", help="smallest slowdown that fails"),
    alpha: float = typer.Option(0.01, "--alpha", help="significance of the Mann-Whitney test"),
    time_budget: float = typer.Option(300.0, "--time-budget", help="seconds of measuring (processes keep "
                                                                   "alternating until every interval is narrower "
                                                                   "than the threshold or this runs out)"),
    stages: Optional[str] = typer.Option(None, "--stages", help="comma-separated steps to gate (default: all)"),
    columns: Optional[str] = typer.Option(None, "--columns", help=COLUMNS_HELP),
    backends: Optional[str] = typer.Option(None, "--backends", hidden=True, help="old name of --columns"),
    allow_dirty: bool = typer.Option(False, "--allow-dirty", help="measure uncommitted changes as the head"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
    markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the report (PR comment) here"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the gate's result as JSON"),
    keep: Optional[Path] = typer.Option(None, "--keep", help="keep every process's run JSON in this directory"),
) -> None:
    """Run base and head interleaved on this machine until the ratios resolve; exit 1 on a regression."""
    apply_thread_env()
    from swishbench.harness import gate as gate_mod
    from swishbench.harness.report import compare_report
    from swishbench.harness.scene.spec import resolve_path

    t = parse_threshold(threshold)
    scene = resolve_path(scene_file or "gate.toml")
    if not scene.is_file():
        raise ConfigError(f"{scene}: no such scene file")
    chosen = scene_columns(columns, backends, console)
    gate_mod.preflight(base, None, allow_dirty)  # no such revision, a dirty worktree: before any work
    with progress_bar("pairs") as bar:
        task = bar.add_task("gate (base/head pairs)", total=None)

        def tick(pairs, width, seconds):
            text = "" if width is None else f", widest interval {100 * width:.1f}% (runs until every one lies on one side of {100 * (1 + t):g}%)"
            bar.update(task, completed=pairs, description=f"gate: {pairs} pairs{text}")

        result = gate_mod.gate(scene, base, threshold=t, alpha=alpha, time_budget_s=time_budget,
                               stages=stages.split(",") if stages else None, backends=chosen,
                               artifacts=artifacts_dir, allow_dirty=allow_dirty, accepted=accepted_default(),
                               progress=tick, keep=keep)
    comparison = result["comparison"]
    out.print(compare_report.terminal(comparison))
    unit = "pairs of rounds" if result["mode"] == "paired rounds" else "pairs of processes"
    pinned = "" if result.get("pinned_cpu") is None else f", measuring threads pinned to CPU {result['pinned_cpu']}"
    method = f"{result['pairs']} {unit} ({result['mode']}; each round's {result['round_statistic']}{pinned})"
    console.print(f"{method} in {result['wall_s']:.0f} s; "
                  + ("every step decided" if result["resolved"]
                     else "not every step decided within the budget (an interval straddles 1 + threshold)"))
    head = f"{result['head_sha'][:10]}" + (" with uncommitted changes" if result.get("head_dirty") else "")
    title = f"swishbench gate: {head} against {base} ({result['base_sha'][:10]})"
    if markdown_path:
        write_text(markdown_path, compare_report.markdown(comparison, title, method=f"Samples: {method}."), console)
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(gate_mod.to_json(result) + "\n")
    raise typer.Exit(comparison.exit_code())
