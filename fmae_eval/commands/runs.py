"""`fmae runs`: the prediction runs of a database, as a table, CSV or JSON (read-only)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import ForceOption, ReadDbOption, Task
from fmae_eval.database.db import Database
from fmae_eval.output import OutputFormat, emit, print_wide, rich_table


def runs(
    db: ReadDbOption,
    task: Annotated[Optional[Task], typer.Option("--task", help="Only the runs of this task; default: every task.")] = None,
    fmt: Annotated[OutputFormat, typer.Option("--format", help="Output format.")] = OutputFormat.table,
    out: Annotated[Optional[Path], typer.Option(help="Write the result to this file.", dir_okay=False)] = None,
    force: ForceOption = False,
) -> None:
    """List the prediction runs: task, kind, modes, scenarios forecast, when made, and the checkpoint
    or imported file (empty for a baseline). Oldest first."""
    from fmae_eval import api

    with user_errors():
        database = Database(db)
        if out is not None:
            database.refuse_as_output(out, force=force)
        listing = api.runs(database, task=None if task is None else task.value)
        if listing.num_rows == 0:
            err_console.print(f"note: {db} has no runs; `fmae predict --db {db} --run NAME --model cv` makes one",
                              highlight=False, markup=False)
        if fmt is OutputFormat.table and out is None:
            print_wide(console, rich_table(listing, "runs"))  # never squeeze a path or a time into ellipses
        else:
            emit(listing, fmt, out, console, title="runs", notes=err_console)
