"""`swishbench sweep`: the speed/accuracy trade over a sweep's points, Pareto fronts and budgets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out, progress_bar
from swishbench.cli.history import record_result
from swishbench.cli.options import check_json_output, scene_columns, write_json, write_text
from swishbench.cli.run import COLUMNS_HELP
from swishbench.errors import ConfigError
from swishbench.thread_env import apply_thread_env


def sweep(
    scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (or a shipped name, e.g. tradeoff.toml); "
                                                           "its [sweep] table gives the axes"),
    vary: Optional[list[str]] = typer.Option(None, "--vary", help="an axis and its values, KEY=V1,V2 "
                                                                  "(repeatable): precision, components, "
                                                                  "hidden_width, hidden_depth, database_size, "
                                                                  "vq_block, vq_codebook, texture, decay, players"),
    budget_mm: Optional[float] = typer.Option(None, "--budget-mm", help="per column: the fastest point within "
                                                                        "this vertex RMSE [mm]"),
    budget_us: Optional[float] = typer.Option(None, "--budget-us", help="per column: the most accurate point "
                                                                        "within this frame cost [us per player]"),
    columns: Optional[str] = typer.Option(None, "--columns", help=COLUMNS_HELP),
    backends: Optional[str] = typer.Option(None, "--backends", hidden=True, help="old name of --columns"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the swishbench.sweep/1 JSON here"),
    record_store: Optional[Path] = typer.Option(None, "--record", help="also append the result to this results "
                                                                    "store (swishbench history)"),
    markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the tables as Markdown here"),
    plot_dir: Optional[Path] = typer.Option(None, "--plot", help="write the scatter plots with the fronts here"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
) -> None:
    """Measure the speed/accuracy trade over the sweep's points; Pareto fronts and budget answers."""
    thread_env = apply_thread_env()
    check_json_output(json_path)
    from swishbench.harness import session
    from swishbench.harness import sweep as sweep_mod
    from swishbench.harness.records.schema import SWEEP_SCHEMA
    from swishbench.harness.report import sweep_report
    from swishbench.harness.scene.spec import load_scene
    from swishbench.harness.scene.sweep_spec import parse_table, parse_vary

    scene, source = load_scene(scene_file)
    spec = parse_vary(list(vary or []), parse_table(scene.sweep, source))
    for name, value in (("--budget-mm", budget_mm), ("--budget-us", budget_us)):
        if value is not None and not value > 0:
            raise ConfigError(f"{name}: must be a positive number, got {value}")
    prepared = session.prepare(scene, source, scene_columns(columns, backends, console), artifacts_dir)
    points = spec.points()
    console.print(f"sweep: {len(points)} points x {len(prepared.specs)} columns over {', '.join(spec.axes())}")

    def on_models(values, found):
        for asset, was_cached in found.items():
            console.print(f"  models for {values}: {asset} " + ("cached" if was_cached else "trained now"))

    with progress_bar("points") as bar:
        task = bar.add_task("sweep", total=len(points))
        result = sweep_mod.run_sweep(prepared, spec, budget_mm, budget_us,
                                     progress=lambda done, total: bar.update(task, completed=done),
                                     on_models=on_models)
    result["machine"]["thread_env"] = thread_env
    out.print(sweep_report.terminal(result))
    if json_path:
        write_json(json_path, result, SWEEP_SCHEMA)
        console.print(f"wrote {json_path}")
    if markdown_path:
        write_text(markdown_path, sweep_report.markdown(result), console)
    record_result(record_store, json.loads(json.dumps(result)), "swishbench sweep")
    if plot_dir:
        for p in sweep_report.write_plots(result, plot_dir):
            console.print(f"wrote {p}")
