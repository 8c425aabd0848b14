"""The `fmae` command line: one Typer app per command group, joined with add_typer."""

from __future__ import annotations

from typing import Annotated

import click
import typer
from typer.core import TyperGroup

from fmae_eval.commands import (
    check,
    ensemble,
    experiment,
    export_parquet,
    features,
    ingest,
    merge,
    metrics,
    parts,
    predict,
    report,
    runs,
    sql,
    submission,
    synth,
    train,
    viz,
)
from fmae_eval.commands.common import console
from fmae_eval.version import __version__

# `fmae --help` lists the commands in the order a user runs them
COMMAND_ORDER = (
    "ingest", "merge", "features", "train", "predict", "ensemble", "runs", "metrics", "viz", "report", "sql", "import", "export", "synth",
    "experiment", "check",
)


class PipelineOrderGroup(TyperGroup):
    """Lists the commands in COMMAND_ORDER (Typer would list single commands before groups)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        """The command names in COMMAND_ORDER (unlisted ones last)."""
        names = super().list_commands(ctx)
        rank = {name: i for i, name in enumerate(COMMAND_ORDER)}
        return sorted(names, key=lambda name: rank.get(name, len(COMMAND_ORDER)))


app = typer.Typer(
    name="fmae",
    cls=PipelineOrderGroup,
    help="Forecast-MAE batch inference and evaluation over DuckDB: ingest driving data, "
    "train, predict, and compute motion-forecasting metrics in SQL.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
)
app.add_typer(ingest.app, name="ingest")
app.command("merge")(merge.merge)
app.add_typer(features.app, name="features")
app.add_typer(train.app, name="train")
app.command("predict")(predict.predict)
app.command("ensemble")(ensemble.ensemble)
app.command("runs")(runs.runs)
app.command("metrics")(metrics.metrics)
app.add_typer(viz.app, name="viz")
app.command("report")(report.report)
app.command("sql")(sql.sql)
submission.import_app.command("parts")(parts.import_parts)
app.add_typer(submission.import_app, name="import")
submission.export_app.command("parquet")(export_parquet.export_parquet)
app.add_typer(submission.export_app, name="export")
app.command("synth")(synth.synth)
app.add_typer(experiment.app, name="experiment")
app.command("check", cls=check.CheckCommand)(check.check)


def _version(value: bool) -> None:
    if value:
        console.print(f"fmae {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Forecast-MAE batch inference and evaluation over DuckDB."""
