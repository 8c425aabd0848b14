"""`fmae predict`: forecasts for the selected scenarios, written as one named run."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import CitiesOption, DbOption, SplitOption, WhereOption, selection
from fmae_eval.errors import FmaeError
from fmae_eval.predict.store import rejection_note


class ModelKind(str, enum.Enum):
    checkpoint = "checkpoint"
    cv = "cv"


def predict(
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="Name of the run; an existing run of that name is replaced.")],
    checkpoint: Annotated[
        Optional[Path],
        typer.Option(help="Model checkpoint: fmae's own, the paper's Lightning checkpoint, or a bare state dict.",
                     exists=True, dir_okay=False),
    ] = None,
    model: Annotated[ModelKind, typer.Option(help="'cv' runs the constant-velocity baseline (no checkpoint).")] = ModelKind.checkpoint,
    split: SplitOption = None,
    cities: CitiesOption = None,
    where: WhereOption = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.", min=1)] = 32,
) -> None:
    """Forecast the focal track of the selected scenarios and store the run in the database.

    Forecasts are stored in the world (city) frame, 6 modes x 60 steps with probabilities
    (one mode with probability 1 for the constant-velocity baseline). The run is written in one
    transaction: an interrupted predict leaves the previous run of that name (if any) intact and
    no partial rows. Scenarios with non-finite forecasts are left out, named on stderr and
    recorded in ingest_errors (stage predict); the exit code is then 1.
    """
    from fmae_eval import api

    with user_errors(interrupted="the run was not written (a run is written whole or not at all); an "
                     "existing run of that name is unchanged"):
        chosen = selection(split, cities, where)
        if model is ModelKind.cv and checkpoint is not None:
            raise FmaeError("--model cv takes no --checkpoint")
        if model is ModelKind.checkpoint and checkpoint is None:
            raise FmaeError("give --checkpoint CKPT, or --model cv for the constant-velocity baseline")
        written = api.predict(db, run, checkpoint=checkpoint, cv=model is ModelKind.cv, split=chosen.split,
                              cities=chosen.cities, where=chosen.where, batch_size=batch_size, console=err_console)
    console.print(f"run [bold]{escape(run)}[/]: {written.scenarios} scenarios forecast ({escape(chosen.describe())}) "
                  f"-> {escape(str(db))}")
    if written.rejected:
        err_console.print(rejection_note(run, written.rejected), markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1)
