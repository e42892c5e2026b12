"""`swishbench gate`: base and head measured interleaved on this machine, judged by the base's rules."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out, progress_bar
from swishbench.cli.history import record_result
from swishbench.cli.options import parse_threshold, scene_columns, write_text
from swishbench.cli.run import COLUMNS_HELP
from swishbench.errors import CannotJudgeError, ConfigError
from swishbench.thread_env import apply_thread_env


def gate(
    scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (default: the shipped gate.toml)"),
    base: str = typer.Option(..., "--base", help="the base: a revision (HEAD~1), or a branch (origin/main: "
                                                 "its merge-base with HEAD, so every commit of a change is gated)"),
    threshold: str = typer.Option("10%", "--threshold", help="smallest slowdown that fails"),
    alpha: float = typer.Option(0.05, "--alpha", help="familywise false-alarm rate, split over every gated step, "
                                                      "statistic and look"),
    time_budget: float = typer.Option(300.0, "--time-budget", help="seconds of measuring: the gate looks at its "
                                                                   "--looks and stops at the first look where "
                                                                   "every step is judged; a step still undecided "
                                                                   "when this runs out is exit 3"),
    stages: Optional[str] = typer.Option(None, "--stages", help="comma-separated steps to gate (default: all)"),
    columns: Optional[str] = typer.Option(None, "--columns", help=COLUMNS_HELP),
    backends: Optional[str] = typer.Option(None, "--backends", hidden=True, help="old name of --columns"),
    allow_dirty: bool = typer.Option(False, "--allow-dirty", help="measure uncommitted changes as the head"),
    allow_unpinned: bool = typer.Option(False, "--allow-unpinned", help="gate where threads cannot be pinned "
                                                                        "(named so in the report's first line)"),
    reviewed_acceptances: bool = typer.Option(False, "--reviewed-acceptances", help="apply accepted regressions "
                                              "the head adds (by default only the base's file counts)"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
    markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the report (PR comment) here"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the gate's result as JSON"),
    record_store: Optional[Path] = typer.Option(None, "--record", help="also append the result to this results "
                                                                    "store (swishbench history)"),
    keep: Optional[Path] = typer.Option(None, "--keep", help="keep every process's run JSON in this directory"),
    looks: Optional[str] = typer.Option(None, "--looks", help="the blocks (of 10 pairs) at which the gate looks "
                                        "(default 16,32,64,128); the familywise correction counts every one"),
) -> None:
    """Run base and head interleaved on this machine until every step is judged. Exit 0 judged and no
    regression, 1 a regression, 3 could not judge (why is printed), 2 bad input."""
    apply_thread_env()
    from swishbench.harness import gate as gate_mod
    from swishbench.harness.report import compare_report
    from swishbench.harness.scene.spec import resolve_path

    t = parse_threshold(threshold)
    if not 0.0 < alpha < 1.0:
        raise ConfigError(f"--alpha: must be in (0, 1), got {alpha}")
    scene = resolve_path(scene_file or "gate.toml")
    if not scene.is_file():
        from swishbench.config import SCENES, missing_spec

        raise missing_spec(scene, SCENES)
    chosen = scene_columns(columns, backends, console)
    try:
        planned = tuple(int(v) for v in looks.split(",")) if looks else gate_mod.LOOKS
    except ValueError:
        raise ConfigError(f"--looks: comma-separated block counts like 16,24,32, got {looks!r}") from None
    if not planned or min(planned) < 2 or list(planned) != sorted(set(planned)):
        raise ConfigError(f"--looks: increasing block counts of at least 2, got {looks!r}")
    gate_mod.preflight(base, None, allow_dirty)  # no such revision, a dirty worktree: before any work
    try:
        with progress_bar("pairs") as bar:
            task = bar.add_task("gate (base/head pairs)", total=None)

            def tick(pairs, width, seconds):
                text = "" if width is None else f", widest interval {100 * width:.1f}%"
                bar.update(task, completed=pairs, description=f"gate: {pairs} pairs{text}")

            result = gate_mod.gate(scene, base, threshold=t, alpha=alpha, time_budget_s=time_budget,
                                   stages=stages.split(",") if stages else None, backends=chosen,
                                   artifacts=artifacts_dir, allow_dirty=allow_dirty, allow_unpinned=allow_unpinned,
                                   reviewed_acceptances=reviewed_acceptances, progress=tick, keep=keep,
                                   looks=planned)
    except CannotJudgeError as e:
        if markdown_path:
            write_text(markdown_path, f"## swishbench gate against {base}\n\n**COULD NOT JUDGE**: {e}\n", console)
        raise
    comparison = result["comparison"]
    out.print(compare_report.terminal(comparison))
    unit = "pairs of rounds" if result["mode"] == "paired rounds" else "pairs of processes"
    pinned = ("UNPINNED" if result.get("pinned_cpu") is None
              else f"measuring threads pinned to CPU {result['pinned_cpu']}")
    method = f"{result['pairs']} {unit} ({result['mode']}; each round's {result['round_statistic']}; {pinned})"
    console.print(f"{method} in {result['wall_s']:.0f} s; " + compare_report.headline(comparison))
    head = f"{result['head_sha'][:10]}" + (" with uncommitted changes" if result.get("head_dirty") else "")
    title = f"swishbench gate: {head} against {base} ({result['base_sha'][:10]})"
    if result.get("pinned_cpu") is None:
        title += ", UNPINNED"
    if markdown_path:
        write_text(markdown_path, compare_report.markdown(comparison, title, method=f"Samples: {method}."), console)
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(gate_mod.to_json(result) + "\n")
    record_result(record_store, json.loads(gate_mod.to_json(result)), "swishbench gate")
    raise typer.Exit(result["exit_code"])
