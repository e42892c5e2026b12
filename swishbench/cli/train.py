"""`swishbench train`: PCA, SwishNet, the normal-map database and its VQ for each asset."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from swishbench.cli.console import out, progress_bar
from swishbench.cli.evaluate import accuracy_table


def train(
    config: Path = typer.Argument(..., help="config TOML (or a shipped spec name); its [learn] table sets the learning"),
    asset: Optional[list[str]] = typer.Option(None, "--asset", help="train only these assets (repeatable)"),
    out_dir: Path = typer.Option(Path("bakes"), "--out", help="directory of the bakes; models are written beside them"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="also write the reports as JSON"),
) -> None:
    """Learn PCA, SwishNet, the normal-map database and its VQ for each asset (baking it first if missing)."""
    from swishbench.config import load_config, select_assets
    from swishbench.pipeline.learn.train import train_asset

    cfg = load_config(config)
    reports = []
    for name in select_assets(cfg, asset):
        with progress_bar("epochs") as bar:
            task = bar.add_task(f"train {name}", total=cfg.learn.epochs)
            bake_task = []

            def on_bake(done, total):
                if not bake_task:
                    bake_task.append(bar.add_task(f"bake {name}", total=total))
                bar.update(bake_task[0], completed=done, total=total)

            def on_epoch(epoch, total, train_loss, val_loss):
                bar.update(task, completed=epoch, description=f"train {name} (val loss {val_loss:.2e})")

            dyn_task = []

            def on_dynamics(step, total, loss):
                if not dyn_task:
                    dyn_task.append(bar.add_task(f"dynamics {name}", total=total))
                bar.update(dyn_task[0], completed=step, description=f"dynamics {name} (rollout loss {loss:.3f})")

            report = train_asset(cfg, name, out_dir, progress=on_epoch, bake_progress=on_bake,
                                 dynamics_progress=on_dynamics)
            bar.update(task, completed=cfg.learn.epochs, total=cfg.learn.epochs)
        reports.append(report)
        out.print(learn_table(report))
    if json_path:
        json_path.write_text(json.dumps(reports, indent=2))


def learn_table(report: dict) -> Table:
    vq = report["vq"]
    table = accuracy_table(report["asset"], report["test"])
    table.title = f"Learning report: {report['asset']} ({report['training_poses']} training poses)"
    extra = [
        ("training vertex RMSE, SwishNet (mm)", f"{report['train_rmse_mm']:.3f}", ""),
        ("validation vertex RMSE, SwishNet (mm)", "-" if report["val_rmse_mm"] is None else f"{report['val_rmse_mm']:.3f}", ""),
        ("epochs (best)", f"{report['epochs']} ({report['best_epoch']})", ""),
        ("explained variance at K = " + ", ".join(report["explained_variance"]),
         ", ".join(f"{100 * v:.2f}" for v in report["explained_variance"].values()) + " %", ""),
        ("normal DB maps / VQ codebook / block", f"{vq['maps']} / {vq['codebook_entries']} / {vq['block']}x{vq['block']}", ""),
        ("DB bytes: BC5 / RG8 / VQ", f"{vq['bytes_bc5']} / {vq['bytes_rg8']} / {vq['bytes_compressed']}", ""),
        ("VQ ratio vs BC5 (vs RG8)", f"{vq['ratio_vs_bc5']:.2f}x ({vq['ratio_vs_rg8']:.2f}x)", ">= 5x"),
        ("VQ angular error mean / max (deg)", f"{vq['mean_angular_error_deg']:.3f} / {vq['max_angular_error_deg']:.2f}", "mean <= 1"),
        ("VQ PSNR (dB)", f"{vq['psnr_db']:.1f}", ""),
        ("VQ error energy above 0.25 cycles/texel", f"{100 * vq['error_energy_above_quarter_cycle']:.1f} %", ""),
        ("wall time (s)", f"{report['wall_s']:.1f}", ""),
    ]
    dyn = report.get("dynamics")
    if dyn and "stateless" in dyn:  # held-out dynamic animations, rolled out from a cold start
        extra += [
            (f"dynamic held-out RMSE, stateless (mm, {dyn['test_animations']} animations)",
             f"{dyn['stateless']['rmse_mm']:.3f}", ""),
            ("dynamic held-out RMSE, stateless + dynamics (mm)", f"{dyn['dynamics']['rmse_mm']:.3f}",
             f"<= {dyn['stateless']['rmse_mm'] / 2:.3f} (half)"),
            ("dynamics model: parameters, training steps (s)", f"{dyn['parameters']}, {dyn['train_s']:.1f}", ""),
        ]
    for r in extra:
        table.add_row(*r)
    return table
