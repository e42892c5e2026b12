"""`swishbench learning-curve`: held-out error against the number of training poses."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import out, progress_bar
from swishbench.cli.options import check_validator


def learning_curve(
    config: Path = typer.Argument(..., help="bake config TOML (or a shipped spec name): the asset, its bake and "
                                            "learn settings; its bake's test poses are the curve's test set"),
    asset: Optional[str] = typer.Option(None, "--asset", help="the asset (default: the config's first)"),
    sizes: str = typer.Option(",".join(str(s) for s in (25, 50, 100, 200, 400, 800, 1600)), "--sizes",
                              help="training-pose counts, comma-separated (nested subsets of one pool)"),
    seeds: int = typer.Option(1, "--seeds", min=1, help="trainings per size, with different seeds (their spread "
                                                        "is reported beside the test set's interval)"),
    budget_mm: Optional[float] = typer.Option(None, "--budget-mm", min=0.0,
                                              help="answer: training poses the fitted power law needs for this "
                                                   "held-out vertex RMSE, in mm"),
    production: str = typer.Option("production.toml", "--production",
                                   help="config whose bake cost per pose is estimated beside ('' for none)"),
    out_dir: Path = typer.Option(Path("bakes"), "--out", help="directory of the bakes; the curve's extra bake and "
                                                              "per-size results go to OUT/learning_curve/ASSET"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the result (swishbench.learning_curve/1)"),
    plot_path: Optional[Path] = typer.Option(None, "--plot", help="write the curve as a PNG"),
    active: bool = typer.Option(False, "--active", help="instead: poses an ensemble is unsure of against as many "
                                                        "Sobol poses, round by round, on the same test set"),
    rounds: int = typer.Option(4, "--rounds", min=1, help="--active: rounds of picking and baking"),
    batch: int = typer.Option(100, "--batch", min=1, help="--active: poses added a round, to each arm"),
    members: int = typer.Option(4, "--members", min=2, help="--active: ensemble members that score candidates"),
) -> None:
    """Bake once at the largest size, train on nested subsets, and fit how the held-out error falls with poses
    (or, with --active, compare poses picked where the model is unsure with blind Sobol poses)."""
    from swishbench.config import load_config, select_assets
    from swishbench.errors import SwishbenchError
    from swishbench.harness.records.schema import LEARNING_CURVE_SCHEMA
    from swishbench.harness.report.learning_curve_report import curve_plot, curve_table, summary_lines
    from swishbench.harness.learning.curve import learning_curve as run_curve

    check_validator("learning-curve")  # its result is validated, --json or not
    try:
        size_list = [int(s) for s in sizes.split(",") if s.strip()]
    except ValueError:
        raise SwishbenchError(f"--sizes: comma-separated integers expected, got {sizes!r}") from None
    cfg = load_config(config)
    name = select_assets(cfg, [asset] if asset else None)[0]
    if active:
        return _active(cfg, name, out_dir, rounds, batch, members, json_path, plot_path)
    prod = load_config(production) if production else None
    with progress_bar("steps") as bar:
        tasks: dict = {}
        on_bake = _bake_reporter(bar, tasks, name)

        def on_epoch(n, seed, epoch, total):
            key = (n, seed)
            if key not in tasks:
                tasks[key] = bar.add_task(f"train {n} poses" + (f" (seed {seed})" if seeds > 1 else ""), total=total or 1)
            if isinstance(epoch, str):  # "trained", or "read back" from an earlier, interrupted run
                bar.update(tasks[key], completed=bar.tasks[tasks[key]].total, description=f"train {n} poses ({epoch})")
            else:
                bar.update(tasks[key], completed=epoch, total=total)

        result = run_curve(cfg, name, out_dir, sizes=size_list, seeds=seeds, budget_mm=budget_mm, production=prod,
                           bake_progress=on_bake, size_progress=on_epoch)
    _emit(result, LEARNING_CURVE_SCHEMA, curve_table, summary_lines, curve_plot, json_path, plot_path)


def _active(cfg, name, out_dir, rounds, batch, members, json_path, plot_path) -> None:
    from swishbench.harness.records.schema import ACTIVE_POSES_SCHEMA
    from swishbench.harness.report.learning_curve_report import active_plot, active_summary, active_table
    from swishbench.harness.learning.active import active_poses

    with progress_bar("steps") as bar:
        tasks: dict = {}
        steps = bar.add_task(f"rounds of {name}", total=(rounds + 1) * 2 + rounds)
        on_bake = _bake_reporter(bar, tasks, name)

        def on_step(label):
            bar.update(steps, advance=1, description=label)

        result = active_poses(cfg, name, out_dir, rounds=rounds, batch=batch, members=members,
                              bake_progress=on_bake, step_progress=on_step)
    _emit(result, ACTIVE_POSES_SCHEMA, active_table, active_summary, active_plot, json_path, plot_path)


def _bake_reporter(bar, tasks: dict, name: str):
    """``bake_progress(label, done, total)``: one bar a bake."""
    def on_bake(label, done, total):
        if label not in tasks:
            tasks[label] = bar.add_task(f"{label} {name}", total=total)
        bar.update(tasks[label], completed=done, total=total)

    return on_bake


def _emit(result: dict, schema: dict, table, summary, plot, json_path: Path | None, plot_path: Path | None) -> None:
    """Validate, print the table and its summary, write the JSON and the plot."""
    from swishbench.harness.records.schema import validate

    validate(result, schema)
    out.print(table(result))
    for line in summary(result):
        out.print(line)
    if json_path:
        json_path.write_text(json.dumps(result, indent=2) + "\n")
        out.print(f"wrote {json_path}")
    if plot_path:
        plot(result, plot_path)
        out.print(f"wrote {plot_path}")
