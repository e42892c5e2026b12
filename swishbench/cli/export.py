"""`swishbench export`: posed meshes, normal maps and a preview image of a bake."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import out
from swishbench.errors import SwishbenchError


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
