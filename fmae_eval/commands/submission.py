"""`fmae import submission|ros2-predictions` and `fmae export submission`: Argoverse 2 challenge files and
Autoware's recorded forecasts; the `fmae export` group
(`fmae export mcap` is in commands/export_mcap.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.export_mcap import export_mcap
from fmae_eval.commands.options import DEFAULT_TASK, DbOption, ForceOption, TaskOption
from fmae_eval.database.db import Database
from fmae_eval.exports.submission import (
    SubmissionProblem,
    read_submission,
    write_submission,
)
from fmae_eval.failures import IngestFailure
from fmae_eval.predict.store import EmptyRunError, RunInfo, file_sha256, store_run

import_app = typer.Typer(help="Bring forecasts made elsewhere into the database.", no_args_is_help=True)
export_app = typer.Typer(help="Write runs and scenarios out in other tools' formats: Argoverse 2 submissions, "
                         "MCAP logs for Foxglove.", no_args_is_help=True)

EXIT_SOME_REJECTED = 1
SHOWN_PROBLEMS = 10


@import_app.command("submission")
def import_submission(
    file: Annotated[Path, typer.Argument(help="An av2 ChallengeSubmission parquet file.", exists=True, dir_okay=False)],
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="Name of the run; an existing run of that name is replaced.")],
    task: TaskOption = DEFAULT_TASK,
) -> None:
    """Import an Argoverse 2 challenge submission as a run, so any model's forecasts can be scored.

    Columns: scenario_id, track_id, probability, predicted_trajectory_x, predicted_trajectory_y.
    Scenarios with unknown ids, a non-focal track, wrong shapes or probabilities that do not sum
    to 1 are not imported; each is listed, recorded in ingest_errors (stage import_submission),
    and the exit code is 1. With no valid scenario at all, an existing run of that name is kept.

    --task multi-agent: the multi-agent challenge's file. Each scenario needs every scored track
    (category 2 or 3 at the current step) and no other, each with the same K <= 6 rows; a track's
    k-th row is joint world k, whose probability is repeated on every track's k-th row.
    """
    with user_errors(interrupted="nothing was imported; an existing run of that name is unchanged"):
        with Database(db).require().writer() as con:
            rows, problems = read_submission(con, file, task.value)
            rejected = [IngestFailure(str(file.resolve()), p.scenario_id, "import_submission", p.reason)
                        for p in problems]
            try:
                stored = store_run(con, RunInfo(run=run, kind="submission", checkpoint_path=str(file.resolve()),
                                                checkpoint_sha256=file_sha256(file), task=task.value),
                                   rows, rejected)
            except EmptyRunError as exc:
                _list_rejected(_with_store_rejections(problems, exc.rejected, len(rejected)))
                raise
            written = stored.scenarios
            problems = _with_store_rejections(problems, stored.rejected, len(rejected))
    console.print(f"run [bold]{escape(run)}[/]: {written} scenarios imported from {escape(str(file))}")
    if problems:
        _list_rejected(problems)
        raise typer.Exit(EXIT_SOME_REJECTED)


def _with_store_rejections(problems: list[SubmissionProblem], rejected: tuple[IngestFailure, ...],
                           given: int) -> list[SubmissionProblem]:
    """`problems` and the scenarios the run store left out itself (after the `given` rejections passed
    to it): implausible forecasts, said like the others."""
    return [*problems, *(SubmissionProblem(f.scenario_id, f.error) for f in rejected[given:])]


def _list_rejected(problems: list[SubmissionProblem]) -> None:
    if not problems:
        return
    err_console.print(f"[red]{len(problems)} scenarios rejected:[/]")
    for p in problems[:SHOWN_PROBLEMS]:
        err_console.print(f"  [red]✗[/] {escape(p.scenario_id or '(no scenario id)')}: {escape(p.reason)}", highlight=False)
    if len(problems) > SHOWN_PROBLEMS:
        err_console.print(f"  ... {len(problems) - SHOWN_PROBLEMS} more in ingest_errors", highlight=False)


@export_app.command("submission")
def export_submission(
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="The run to export.")],
    out: Annotated[Path, typer.Option("--out", help="The parquet file to write.", dir_okay=False)],
    task: TaskOption = DEFAULT_TASK,
    force: ForceOption = False,
) -> None:
    """Write a run as an Argoverse 2 challenge submission parquet (av2's ChallengeSubmission.from_parquet reads it).

    --task multi-agent: a multi-agent run, in the multi-agent challenge's layout (every scored
    track's rows in joint-world order, each world's probability on every track's row)."""
    with user_errors(interrupted="no file was written"):
        database = Database(db)
        database.refuse_as_output(out, force=force)
        with database.reader() as con:
            written = write_submission(con, run, out, task.value, force=force)
    console.print(f"wrote {written} scenarios of run {escape(run)} to {escape(str(out))}")


export_app.command("mcap")(export_mcap)


@import_app.command("ros2-predictions")
def import_ros2_predictions(
    bags: Annotated[list[Path], typer.Argument(help="The ROS 2 bags the windows were ingested from (as given to "
                                               "`fmae ingest ros2`).", exists=True, show_default=False)],
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="Name of the run; an existing run of that name is replaced.")],
    topic: Annotated[str, typer.Option(help="Topic of autoware_perception_msgs/PredictedObjects.")
                     ] = "/perception/object_recognition/objects",
    map_frame: Annotated[str, typer.Option(help="The frame positions must be in (header.frame_id), as given to "
                                           "`fmae ingest ros2 --map-frame`.")] = "map",
) -> None:
    """Import the forecasts an Autoware stack recorded (PredictedObjects) as a run, scored like any model's.

    For each window of the bags: the message nearest its current step (within 30 ms), the focal
    track's object by UUID, its 6 most confident paths that last 6 s, resampled to the 60 future
    steps at 10 Hz from each path's time_step; probabilities are the confidences normalised.
    Windows without them are rejected, listed, recorded in ingest_errors (stage
    import_ros2_predictions), and the exit code is 1; so are windows whose paths have a negative
    or non-finite confidence, or all confidence 0. Messages must be in the map frame (a message in
    another frame stops the bag there). Then `fmae metrics --run NAME --run OTHER`.
    """
    from fmae_eval.exports.ros2_predictions import read_predictions
    from fmae_eval.sources.ros2.bags import discover_bags

    with user_errors(interrupted="nothing was imported; an existing run of that name is unchanged"):
        found = discover_bags(bags)
        with Database(db).require().writer() as con:
            imported = read_predictions(con, found, topic, map_frame)
            problems = [SubmissionProblem(f.scenario_id, f.error) for f in imported.rejected]
            try:
                stored = store_run(con, RunInfo(run=run, kind="ros2", checkpoint_path=", ".join(map(str, found))),
                                   imported.rows, imported.rejected)
            except EmptyRunError as exc:
                _list_rejected(_with_store_rejections(problems, exc.rejected, len(imported.rejected)))
                raise
            written = stored.scenarios
            problems = _with_store_rejections(problems, stored.rejected, len(imported.rejected))
    console.print(f"run [bold]{escape(run)}[/]: {written} of {imported.windows} windows imported from "
                  f"{len(found)} bag{'s' if len(found) != 1 else ''}")
    if problems:
        _list_rejected(problems)
        raise typer.Exit(EXIT_SOME_REJECTED)
