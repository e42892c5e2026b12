"""`swishbench stress`: every backend and dtype through the inputs where numerics break."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out, progress_bar
from swishbench.cli.history import record_result
from swishbench.errors import ConfigError
from swishbench.thread_env import apply_thread_env


def stress(
    target: Optional[Path] = typer.Argument(None, help="a scene TOML (its first asset's model and bake) or a "
                                                       "model file (.h5, no ground truth); default: the default scene"),
    backends: Optional[str] = typer.Option(None, "--backends", help="backend:device:dtype list, e.g. "
                                                                    "numba:cpu:float32,torch:cuda:float16 "
                                                                    "(default: every available one on the CPU)"),
    cases: Optional[str] = typer.Option(None, "--cases", help="comma-separated case names (default: all)"),
    cuda: bool = typer.Option(False, "--cuda", help="with the default backends: the CUDA ones too"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the map as JSON here"),
    record_store: Optional[Path] = typer.Option(None, "--record", help="also append the result to this results "
                                                                    "store (swishbench history)"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
) -> None:
    """Drive every backend and dtype through the inputs where numerics break; print the stability map."""
    apply_thread_env()
    from swishbench.harness import stress as stress_mod
    from swishbench.harness.report.stress_report import terminal

    chosen = [c.strip() for c in cases.split(",")] if cases else None
    unknown = [c for c in chosen or [] if c not in stress_mod.CASE_NAMES]
    if unknown:
        raise ConfigError(f"--cases: unknown case '{unknown[0]}'; cases: {', '.join(stress_mod.CASE_NAMES)}")
    targets = stress_mod.targets_for(backends.split(",") if backends else None,
                                     devices=("cpu", "cuda") if cuda else ("cpu",))
    model, eval_set, limits, source = stress_mod.load_target(target, artifacts_dir)
    n = len(chosen or stress_mod.CASE_NAMES) * len(targets)
    with progress_bar("cells") as bar:
        task = bar.add_task("stress", total=n)
        result = stress_mod.run_stress(model, eval_set, limits, targets, chosen,
                                       progress=lambda done, total, case, label: bar.update(
                                           task, completed=done, description=f"{case} on {label}"))
    from swishbench.machine import machine_info

    result.update(schema="swishbench.stress/1", source=source, machine=machine_info())
    out.print(terminal(result))
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=1) + "\n")
        console.print(f"wrote {json_path}")
    record_result(record_store, json.loads(json.dumps(result)), "swishbench stress")
