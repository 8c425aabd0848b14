"""`fmae import parts`: a run's staged forecasts (Parquet parts) written into the database."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import DbOption


def import_parts(
    folder: Annotated[Path, typer.Argument(help="A folder of staged forecasts: run.json and part-*.parquet, as "
                                           "`fmae predict` keeps them when it cannot write the database.",
                                           file_okay=False)],
    db: DbOption,
) -> None:
    """Write the run staged in FOLDER into the database, in one transaction.

    `fmae predict` stages its forecasts as Parquet parts and writes them at the end; when the
    database stayed locked by another process it keeps the folder and names it. This command
    writes that run (replacing a run of the same name, with the same checks as predict: scenarios
    with non-finite forecasts are left out and recorded in ingest_errors, exit code 1) and then
    removes the folder fmae kept. A folder without run.json is incomplete and refused.
    """
    from fmae_eval import api

    with user_errors():
        info, written = api.import_parts(folder, db)
    console.print(f"run [bold]{escape(info.run)}[/]: {written.scenarios} scenarios imported from {escape(str(folder))}")
    if written.rejected:
        err_console.print(written.rejection_note(info.run), markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1)
