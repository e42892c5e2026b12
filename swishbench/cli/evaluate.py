"""`swishbench eval`: a model's accuracy on the test poses of a bake."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from swishbench.cli.console import out


def evaluate_cmd(
    model: Path = typer.Argument(..., help="a model file written by `swishbench train`"),
    bake_file: Path = typer.Argument(..., help="the bake file to measure against (its test poses)"),
) -> None:
    """Accuracy of a model on the test poses of a bake."""
    from swishbench.pipeline.learn.evaluate import evaluate
    from swishbench.pipeline.learn.model import load_model

    m = load_model(model)
    out.print(accuracy_table(m.asset, evaluate(m, bake_file)))


def accuracy_table(asset: str, acc: dict) -> Table:
    table = Table(title=f"Accuracy on held-out poses: {asset}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("goal", justify="right")
    if not acc.get("test_poses"):
        table.add_row("test poses", "0", "")
        return table
    rows = [
        ("test poses", f"{acc['test_poses']}", ""),
        (f"PCA explained variance (K={acc['components']})", f"{100 * acc['explained_variance']:.3f} %", ">= 99.5 %"),
        ("vertex RMSE, PCA truncation (mm)", f"{acc['pca']['rmse_mm']:.3f}", ""),
        ("vertex max, PCA truncation (mm)", f"{acc['pca']['max_mm']:.3f}", ""),
        ("vertex RMSE, SwishNet (mm)", f"{acc['network']['rmse_mm']:.3f}", "<= 2 mm"),
        ("vertex max, SwishNet (mm)", f"{acc['network']['max_mm']:.3f}", ""),
        ("normal map, selected DB map, mean (deg)", f"{acc['normal_selected_mean_deg']:.3f}", ""),
        ("normal map, selected + VQ, mean (deg)", f"{acc['normal_selected_vq_mean_deg']:.3f}", ""),
        ("normal map, flat map for scale, mean (deg)", f"{acc['normal_flat_mean_deg']:.3f}", ""),
    ]
    for r in rows:
        table.add_row(*r)
    return table
