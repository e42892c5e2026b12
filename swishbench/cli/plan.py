"""`swishbench plan`: what a scene requires, without running it."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out
from swishbench.cli.options import write_json


def plan(
    scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (default: the embedded default scene)"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the plan as JSON here"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
) -> None:
    """What a scene requires, without running it: assets (cached or not), stages, allocations."""
    from swishbench.harness import session
    from swishbench.harness.plan import make_plan, plan_renderable
    from swishbench.harness.records.schema import PLAN_SCHEMA
    from swishbench.harness.scene.spec import load_scene

    scene, source = load_scene(scene_file)
    result = make_plan(session.prepare(scene, source, None, artifacts_dir, check_backends=False))
    out.print(plan_renderable(result))
    if json_path:
        write_json(json_path, result, PLAN_SCHEMA)
        console.print(f"wrote {json_path}")
