"""`swishbench gate-worker` (hidden): the gate's measuring process of one tree."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Optional

import typer

from swishbench.thread_env import apply_thread_env


def gate_worker(
    scene_file: Path = typer.Argument(..., help="scene TOML"),
    columns: Optional[str] = typer.Option(None, "--columns", help="comma-separated scene columns"),
    # The gate of any later revision drives this worker with --backends: it stays.
    backends: Optional[str] = typer.Option(None, "--backends", hidden=True, help="old name of --columns"),
    artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
) -> None:
    """The gate's measuring process (one JSON line per round asked for on stdin)."""
    apply_thread_env()
    from swishbench.harness.gate_worker import serve

    chosen = columns or backends
    protocol = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):  # only the protocol's lines go to stdout
        serve(scene_file, chosen.split(",") if chosen else None, artifacts_dir, sys.stdin, protocol)
