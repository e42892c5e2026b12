"""The ``swishbench`` command line: one module per command (typer + rich), as asv's
``commands/``; each module holds its command's options and output, the work itself is in
:mod:`swishbench.pipeline` and :mod:`swishbench.harness`."""

from __future__ import annotations

import sys

import typer
from rich.markup import escape

from swishbench.cli import (
    backends,
    bake,
    compare,
    evaluate,
    export,
    gate,
    gate_worker,
    history,
    learning_curve,
    plan,
    run,
    stress,
    sweep,
    train,
)
from swishbench.cli.console import console
from swishbench.errors import SwishbenchError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Swish neural cloth, benchmarked across backends.")
app.command()(bake.bake)
app.command()(train.train)
app.command("learning-curve")(learning_curve.learning_curve)
app.command("eval")(evaluate.evaluate_cmd)
app.command()(export.export)
app.command()(backends.backends)
app.command()(run.run)
app.command()(sweep.sweep)
app.command()(stress.stress)
app.command("compare")(compare.compare)
app.command("gate")(gate.gate)
app.command("gate-worker", hidden=True)(gate_worker.gate_worker)
app.command()(plan.plan)
app.command()(history.record)
app.add_typer(history.app, name="history")


def main() -> None:
    try:
        code = app(standalone_mode=False)
        if isinstance(code, int) and code:  # click turns Ctrl-C into a return code of 130
            if code == 130:
                console.print("interrupted; committed batches are kept (re-run with --resume)")
            sys.exit(code)
    except SwishbenchError as e:
        what = "could not judge" if e.exit_code == 3 else "error"
        console.print(f"[bold red]{what}:[/] {escape(str(e))}", highlight=False)
        sys.exit(e.exit_code)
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
