"""`swishbench run`: a scene on every selected column, Swish's tables side by side with accuracy."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out, progress_bar
from swishbench.cli.history import record_result
from swishbench.cli.options import check_json_output, parse_players, scene_columns, write_json, write_text
from swishbench.thread_env import apply_thread_env

COLUMNS_HELP = "comma-separated column labels of the scene's [[backends]] tables (default: all)"


def run(
    scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (or a shipped name, e.g. madden21.toml); "
                                                           "default: the embedded default scene"),
    columns: Optional[str] = typer.Option(None, "--columns", help=COLUMNS_HELP),
    backends: Optional[str] = typer.Option(None, "--backends", hidden=True, help="old name of --columns"),
    players: Optional[str] = typer.Option(None, "--players", help="sweep player counts, e.g. 1,22,93,1024"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the swishbench.run/2 JSON here"),
    record_store: Optional[Path] = typer.Option(None, "--record", help="also append the result to this results "
                                                                    "store (swishbench history)"),
    markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the tables as Markdown here"),
    plot_dir: Optional[Path] = typer.Option(None, "--plot", help="write PNG charts into this directory"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache "
                                                                         "(default: scene's, $SWISHBENCH_CACHE, ~/.cache/swishbench)"),
    cold_cache: bool = typer.Option(False, "--cold-cache", help="also take cold-cache samples (each after a "
                                                               "cache flush), beside the warm ones"),
) -> None:
    """Run a scene on every selected backend and print Swish's tables side by side, with accuracy."""
    thread_env = apply_thread_env()
    check_json_output(json_path)
    from swishbench.harness import session
    from swishbench.harness.report.run_report import markdown, terminal
    from swishbench.harness.scene.spec import load_scene

    scene, source = load_scene(scene_file)
    if cold_cache:
        scene = scene.model_copy(update={"measure": scene.measure.model_copy(update={"cold_cache": True})})
    sweep = parse_players(players)
    prepared = session.prepare(scene, source, scene_columns(columns, backends, console), artifacts_dir)
    arts = ensure_with_progress(prepared)
    for a in arts.values():
        state = "cached: nothing re-baked or re-trained" if a.model_cached else (
            "bake cached, trained now" if a.bake_cached else "baked and trained now")
        console.print(f"{a.asset}: {state} ({a.directory})")
    with progress_bar("rounds") as bar:
        n_points = (len(sweep) if sweep else 0) + 1
        task = bar.add_task("measure", total=scene.measure.rounds * len(prepared.specs) * n_points)

        def tick(r, col):
            bar.update(task, advance=1, description=f"measure {col.name} (round {r + 1})")

        result = session.run(prepared, arts, sweep, progress=tick)
    result["machine"]["thread_env"] = thread_env
    out.print(terminal(result, out.width))
    if json_path:
        from swishbench.harness.records.schema import RUN_SCHEMA

        write_json(json_path, result, RUN_SCHEMA)
        console.print(f"wrote {json_path}")
    if markdown_path:
        write_text(markdown_path, markdown(result), console)
    record_result(record_store, json.loads(json.dumps(result)), "swishbench run")
    if plot_dir:
        from swishbench.harness.report.plots import write_plots

        for p in write_plots(result, plot_dir):
            console.print(f"wrote {p}")


def ensure_with_progress(prepared) -> dict:
    """Bake and train what is missing, with progress bars (poses/s, epochs/s, ETA)."""
    from swishbench.harness import session
    from swishbench.harness.scene import artifacts

    missing = [a for a in prepared.scene.assets() if not artifacts.locate(prepared.cfg, a, prepared.root).model_cached]
    if not missing:
        return session.ensure_artifacts(prepared)
    with progress_bar("steps") as bar:
        tasks: dict = {}

        def on_bake(asset, done, total):
            key = ("bake", asset)
            if key not in tasks:
                tasks[key] = bar.add_task(f"bake {asset} (poses)", total=total)
            bar.update(tasks[key], completed=done, total=total)

        def on_train(asset, epoch, total):
            key = ("train", asset)
            if key not in tasks:
                tasks[key] = bar.add_task(f"train {asset} (epochs)", total=total)
            bar.update(tasks[key], completed=epoch, total=total)

        def on_dynamics(asset, step, total):
            key = ("dynamics", asset)
            if key not in tasks:
                tasks[key] = bar.add_task(f"train {asset} (dynamics steps)", total=total)
            bar.update(tasks[key], completed=step, total=total)

        arts = session.ensure_artifacts(prepared, bake_progress=on_bake, train_progress=on_train,
                                        dynamics_progress=on_dynamics)
        for key, t in tasks.items():
            if key[0] == "train":
                bar.update(t, completed=bar.tasks[t].total)  # early stopping ends before the epoch limit
    return arts
