"""The ``swishbench`` command line (typer + rich)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from rich.markup import escape
from rich.text import Text

from swishbench.errors import SwishbenchError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, help="Swish neural cloth, benchmarked across backends.")
console = Console(stderr=True)
out = Console()


class RateColumn(ProgressColumn):
    """Items per second, in the task's own unit."""

    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("-" if speed is None else f"{speed:.1f} {self.unit}/s", style="cyan")


def progress_bar(unit: str) -> Progress:
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
        RateColumn(unit), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        console=console, transient=False,
    )


@app.command()
def bake(
    config: Path = typer.Argument(..., help="bake config TOML (or the name of a shipped spec, e.g. quick.toml)"),
    asset: Optional[list[str]] = typer.Option(None, "--asset", help="bake only these assets (repeatable)"),
    backend: Optional[str] = typer.Option(None, "--backend", help="solver backend: any registered backend with a cloth_step stage, e.g. numba | torch | warp (default: the config's)"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda (default: the config's)"),
    out_dir: Path = typer.Option(Path("bakes"), "--out", help="directory for <asset>.h5"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted bake from its committed batches"),
    force: bool = typer.Option(False, "--force", help="discard an existing or interrupted bake and start again"),
    executor: str = typer.Option("local", "--executor", help="local (this process) | dask (a Dask cluster)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="dask: scheduler address, e.g. tcp://host:8786 (default: a local cluster on loopback)"),
    workers: Optional[int] = typer.Option(None, "--workers", help="dask, local cluster: worker processes (default: one per core, or per GPU with --device cuda)"),
    threads_per_worker: Optional[int] = typer.Option(None, "--threads-per-worker", help="dask, local cluster: task threads per worker [2: a batch's targets overlap the next solve]"),
    connect_timeout: Optional[float] = typer.Option(None, "--connect-timeout", help="dask: seconds to reach the scheduler [10]"),
) -> None:
    """Simulate every pose sample of each asset and write one HDF5 file per asset."""
    from swishbench.config import load_config, select_assets
    from swishbench.pipeline.bake.executors import make_executor
    from swishbench.pipeline.bake.job import bake_assets

    if backend is not None:
        from swishbench.backends.registry import check_solver_backend

        check_solver_backend(backend, "--backend")
    if device is not None and device not in ("cpu", "cuda"):
        raise SwishbenchError(f"--device: '{device}' is not a device; choose cpu or cuda")
    dask_options = {k: v for k, v in (("scheduler", scheduler), ("workers", workers),
                                      ("threads_per_worker", threads_per_worker),
                                      ("connect_timeout", connect_timeout)) if v is not None}
    if executor != "dask" and dask_options:
        flags = ", ".join("--" + k.replace("_", "-") for k in dask_options)
        raise SwishbenchError(f"{flags}: only with --executor dask")
    cfg = load_config(config)
    if backend or device:
        bake_cfg = cfg.bake.model_copy(update={k: v for k, v in (("backend", backend), ("device", device)) if v})
        cfg = cfg.model_copy(update={"bake": bake_cfg})
    names = select_assets(cfg, asset)
    if executor == "dask":
        dask_options["device"] = cfg.bake.device
    with make_executor(executor, **dask_options) as ex, progress_bar("poses") as bar:
        tasks = {}

        def tick(name, done, total, by_worker):
            if name not in tasks:
                tasks[name] = bar.add_task(f"bake {name}", total=total)
            per_worker = "  " + ", ".join(f"{w}: {n}" for w, n in sorted(by_worker.items())) if by_worker else ""
            bar.update(tasks[name], completed=done, total=total, description=f"bake {name}{per_worker}")

        reports = bake_assets(cfg, names, out_dir, resume=resume, force=force, progress=tick, executor=ex)
    out.print(bake_table(reports))


def _split(report, *keys) -> str:
    """Figures of a bake's protocol split (the solver's time, cf. simulate.run_protocol)."""
    split = report.solver_split
    if report.cached or not all(k in split for k in keys):
        return "-"
    return " / ".join(f"{split[k]:.1f}" for k in keys)


def bake_table(reports) -> Table:
    """One column per asset, one row per figure (fits a narrow terminal)."""
    table = Table(title="Bake report")
    table.add_column("")
    for r in reports:
        table.add_column(r.asset)
    rows = {
        "backend": [r.backend for r in reports],
        "executor": [r.executor for r in reports],
        "poses": [str(r.poses) + (" (cached)" if r.cached else "") for r in reports],
        "sim / in-game vertices": [f"{r.sim_vertices} / {r.game_vertices}" for r in reports],
        "flagged poses": [str(r.flagged["any"]) for r in reports],
        "  not settled": [str(r.flagged["not_settled"]) for r in reports],
        "  penetrating": [str(r.flagged["penetrating"]) for r in reports],
        "  not finite": [str(r.flagged["not_finite"]) for r in reports],
        "max penetration (mm)": [f"{1e3 * r.max_penetration_m:.3f}" for r in reports],
        "max residual (m/s)": [f"{r.max_residual_mps:.4f}" for r in reports],
        "wall time (s)": [f"{r.wall_s:.1f}" for r in reports],
        "  solver / targets / write (s)": ["-" if r.cached else f"{r.solver_s:.1f} / {r.targets_s:.1f} / {r.write_s:.1f}" for r in reports],
        "    kinematics computed / waited for (s)": [_split(r, "kinematics_s", "kinematics_wait_s") for r in reports],
        "    solver frames / state copies (s)": [_split(r, "steps_s", "state_s") for r in reports],
        "poses/s": ["-" if r.cached else f"{r.poses_per_s:.2f}" for r in reports],
        "pose x vertex x substep /s": ["-" if r.cached else f"{r.throughput:.3g}" for r in reports],
        "file": [str(r.path) for r in reports],
    }
    for name, values in rows.items():
        table.add_row(name, *values)
    return table


@app.command()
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

            report = train_asset(cfg, name, out_dir, progress=on_epoch, bake_progress=on_bake)
            bar.update(task, completed=cfg.learn.epochs, total=cfg.learn.epochs)
        reports.append(report)
        out.print(learn_table(report))
    if json_path:
        json_path.write_text(json.dumps(reports, indent=2))


@app.command("eval")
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


def learn_table(report: dict) -> Table:
    vq = report["vq"]
    table = accuracy_table(report["asset"], report["test"])
    table.title = f"Learning report: {report['asset']} ({report['training_poses']} training poses)"
    extra = [
        ("training vertex RMSE, SwishNet (mm)", f"{report['train_rmse_mm']:.3f}", ""),
        ("validation vertex RMSE, SwishNet (mm)", f"{report['val_rmse_mm']:.3f}", ""),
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
    for r in extra:
        table.add_row(*r)
    return table


@app.command()
def export(
    bake_file: Path = typer.Argument(..., help="a bake file written by `swishbench bake`"),
    out_dir: Path = typer.Option(Path("exports"), "--out", help="directory for meshes, PNGs and the preview"),
    poses: Optional[str] = typer.Option(None, "--poses", help="comma-separated pose indices (default: 4 spread out)"),
    mesh_format: str = typer.Option("obj", "--format", help="obj | glb | ply"),
) -> None:
    """Export posed in-game meshes, normal maps (PNG) and a preview image of a bake."""
    from swishbench.pipeline.bake.export import export_bake

    indices = None
    if poses:
        try:
            indices = [int(p) for p in poses.split(",")]
        except ValueError:
            raise SwishbenchError(f"--poses: expected comma-separated integers, got {poses!r}") from None
    written = export_bake(bake_file, out_dir, indices, mesh_format)
    for kind, paths in written.items():
        for p in paths if isinstance(paths, list) else [paths]:
            out.print(f"{kind}: {p}")


@app.command()
def backends() -> None:
    """List the compute backends with their availability."""
    from swishbench.backends.registry import list_backends

    infos = list_backends()
    narrow = out.width < 140  # the notes column would be squeezed to a word a line: notes go below
    table = Table(title="Backends")
    for col in ("name", "version", "devices", "dtypes", "stages", "available") + (() if narrow else ("notes / reason",)):
        table.add_column(col)
    from swishbench.backends.base import RUNTIME_STAGES, STAGES

    def stage_text(stages):
        if set(stages) == set(STAGES):
            return "all (bake + runtime)"
        return "runtime" if set(stages) == set(RUNTIME_STAGES) else ", ".join(stages)

    for info in infos:
        row = [info.name, info.version, ", ".join(info.devices), ", ".join(info.dtypes), stage_text(info.stages),
               "yes" if info.available else "no"]
        table.add_row(*row, *(() if narrow else (info.notes or info.reason,)))
    out.print(table)
    if narrow:
        for info in infos:
            out.print(f"[bold]{info.name}[/]: {escape(info.notes or info.reason)}", highlight=False)


# The harness commands (`run`, `plan`) live with the harness.
from swishbench.harness.commands import register as _register_harness  # noqa: E402

_register_harness(app, console, out, progress_bar)


def main() -> None:
    try:
        code = app(standalone_mode=False)
        if isinstance(code, int) and code:  # click turns Ctrl-C into a return code of 130
            if code == 130:
                console.print("interrupted; committed batches are kept (re-run with --resume)")
            sys.exit(code)
    except SwishbenchError as e:
        console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
        sys.exit(2)
    except KeyboardInterrupt:
        console.print("interrupted; committed batches are kept (re-run with --resume)")
        sys.exit(130)
    except Exception as e:  # click's own usage errors (a wrong option, a missing argument)
        if isinstance(e, _click_classes("ClickException")):
            e.show()
            sys.exit(e.exit_code)
        if isinstance(e, _click_classes("Abort")):
            sys.exit(130)
        raise


def _click_classes(name: str) -> tuple[type, ...]:
    """click's exception class ``name``, and typer's vendored copy of it (typer >= 0.20
    ships its own click, whose exceptions are not click's)."""
    import click

    found = [getattr(click.exceptions, name)]
    try:
        from typer._click import exceptions as vendored
    except ImportError:
        return tuple(found)
    return tuple(dict.fromkeys(found + [getattr(vendored, name, found[0])]))


if __name__ == "__main__":
    main()
