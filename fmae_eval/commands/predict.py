"""`fmae predict`: forecasts for the selected scenarios, written as one named run."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from fmae_eval.allocator import tune_for_batch_work
from fmae_eval.commands.common import DbOption, console, err_console, user_errors
from fmae_eval.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.predict.store import RunInfo, cv_predictions, rejection_note, store_run
from fmae_eval.selection import ScenarioSelection, parse_cities, select_scenario_ids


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
    split: Annotated[Optional[str], typer.Option(help="Only scenarios of this split.")] = None,
    cities: Annotated[Optional[str], typer.Option(help="Only these cities, comma-separated.")] = None,
    where: Annotated[Optional[str], typer.Option(help="SQL predicate over the scenarios table, e.g. \"num_tracks > 20\".")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.", min=1)] = 32,
) -> None:
    """Forecast the focal track of the selected scenarios and store the run in the database.

    Forecasts are stored in the world (city) frame, 6 modes x 60 steps with probabilities
    (one mode with probability 1 for the constant-velocity baseline). The run is written in one
    transaction: an interrupted predict leaves the previous run of that name (if any) intact and
    no partial rows. Scenarios with non-finite forecasts are left out, named on stderr and
    recorded in ingest_errors (stage predict); the exit code is then 1.
    """
    tune_for_batch_work()
    with user_errors():
        selection = ScenarioSelection(split=split, cities=parse_cities(cities), where=where)
        if model is ModelKind.cv and checkpoint is not None:
            raise FmaeError("--model cv takes no --checkpoint")
        if model is ModelKind.checkpoint and checkpoint is None:
            raise FmaeError("give --checkpoint CKPT, or --model cv for the constant-velocity baseline")
        database = Database(db)
        ids = select_scenario_ids(database, selection)
        if model is ModelKind.cv:
            with database.writer() as con:
                rows = cv_predictions(con, ids)
                written = store_run(con, RunInfo(run=run, kind="cv"), rows)
        else:
            from fmae_eval.predict.model_runner import predict_checkpoint

            written = predict_checkpoint(database, checkpoint, run, ids, batch_size, console)
    console.print(f"run [bold]{run}[/]: {written.scenarios} scenarios forecast ({selection.describe()}) -> {db}")
    if written.rejected:
        err_console.print(rejection_note(run, written.rejected), markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1)
