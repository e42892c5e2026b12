"""`swishbench bake`: the transition simulations of every pose sample, one HDF5 file an asset."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from swishbench.cli.console import out, progress_bar
from swishbench.errors import SwishbenchError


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


def _opt(value) -> str:
    return "-" if value is None else f"{value:.1f}"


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
        "dynamic animations x frames (flagged)": [
            f"{r.dynamic_shape[0]} x {r.dynamic_shape[1]} ({r.dynamic_flagged})" if r.dynamic_shape else "-"
            for r in reports],
        "wall time (s)": [f"{r.wall_s:.1f}" for r in reports],
        # Local bakes: wall ~ setup + load + solver + waited + finish; targets and write run
        # behind the solver (targets summed over the pool's tasks).
        "  setup / solver load (s)": [
            "-" if r.cached or r.setup_s is None else f"{r.setup_s:.1f} / " + _opt(r.load_s) for r in reports],
        "  solver / wait for commit / finish (s)": [
            "-" if r.cached else f"{r.solver_s:.1f} / {_opt(r.commit_wait_s)} / {_opt(r.finish_s)}" for r in reports],
        "    kinematics computed / waited for (s)": [_split(r, "kinematics_s", "kinematics_wait_s") for r in reports],
        "    solver frames / state copies (s)": [_split(r, "steps_s", "state_s") for r in reports],
        "  behind solver: targets / write (s)": [
            "-" if r.cached else f"{r.targets_s:.1f} / {r.write_s:.1f}" for r in reports],
        "poses/s": ["-" if r.cached else f"{r.poses_per_s:.2f}" for r in reports],
        "pose x vertex x substep /s": ["-" if r.cached else f"{r.throughput:.3g}" for r in reports],
        "file": [str(r.path) for r in reports],
    }
    for name, values in rows.items():
        table.add_row(name, *values)
    return table
