"""`swishbench backends`: the compute backends with their availability."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from swishbench.cli.console import out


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
            return "all (bake + runtime + dynamics)"
        return "runtime (no dynamics)" if set(stages) == set(RUNTIME_STAGES) else ", ".join(stages)

    for info in infos:
        row = [info.name, info.version, ", ".join(info.devices), ", ".join(info.dtypes), stage_text(info.stages),
               "yes" if info.available else "no"]
        table.add_row(*row, *(() if narrow else (info.notes or info.reason,)))
    out.print(table)
    if narrow:
        for info in infos:
            out.print(f"[bold]{info.name}[/]: {escape(info.notes or info.reason)}", highlight=False)
