"""`fmae report`: one self-contained HTML page comparing runs overall and per slice."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import DbOption
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import DEFAULT_CITY_GROUPS, parse_city_group
from fmae_eval.progress import rate_progress
from fmae_eval.report.collect import GALLERY_SAMPLE, GALLERY_WORST, WORST_TABLE_ROWS


def report(
    db: DbOption,
    run: Annotated[list[str], typer.Option("--run", help="Run to report; repeat to compare runs (differences are "
                                           "to the first, and the gallery's worst are the first run's).")],
    out: Annotated[Path, typer.Option("--out", help="The HTML file to write, e.g. report.html.", dir_okay=False)],
    worst: Annotated[int, typer.Option("--worst", help="Worst scenarios of the first run drawn in the gallery.",
                                       min=0, max=200)] = GALLERY_WORST,
    sample: Annotated[int, typer.Option("--sample", help="Scenarios drawn at random for the gallery (from the "
                                        "other scored ones).", min=0, max=200)] = GALLERY_SAMPLE,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the gallery's random sample.")] = 0,
    worst_rows: Annotated[int, typer.Option("--worst-rows", help="Rows of the worst-scenarios table.",
                                            min=1, max=10_000)] = WORST_TABLE_ROWS,
    train_run: Annotated[list[str], typer.Option("--train-run", help="Training run to chart (repeatable), besides "
                                                 "those found behind the runs' checkpoints.")] = [],
    city_group: Annotated[list[str], typer.Option("--city-group", help="City group for the city_group slice, "
                                                  "NAME=city,city (repeatable); default: the paper's two.")] = [],
) -> None:
    """Write one self-contained HTML report (no server, nothing loaded at view time).

    It compares the runs overall and for every slice (city, city group, object type, trajectory
    type, difficulty) with counts and differences to the first run, charts the metrics, shows the
    training curves of the runs' training (when recorded in this database), a table of the worst
    scenarios and a gallery of the worst and of a random sample with every run's forecast drawn.
    Tables sort by a click on their heading; scenario ids can be pasted into `fmae viz scenario`.
    The numbers are those of `fmae metrics --split SLICE --format json`.
    """
    from fmae_eval.report import ReportConfig, build_report

    with user_errors():
        if out.suffix.lower() not in (".html", ".htm"):
            raise FmaeError(f"--out {out}: the report is an HTML file; give a name ending in .html")
        groups = tuple(parse_city_group(g) for g in city_group) or DEFAULT_CITY_GROUPS
        config = ReportConfig(runs=tuple(run), city_groups=groups, gallery_worst=worst, gallery_sample=sample,
                              seed=seed, worst_rows=worst_rows, train_runs=tuple(train_run))
        database = Database(db).require()
        with rate_progress("steps", err_console) as progress:
            task = progress.add_task("report", total=None)
            result = build_report(database, config, out,
                                  on_start=lambda total: progress.update(task, total=total),
                                  on_step=lambda: progress.advance(task))
    trained = f"; training curves of {', '.join(result.training_runs)}" if result.training_runs else ""
    err_console.print(f"report of {result.scored:,} scored scenarios, {result.gallery} drawn in the gallery"
                      f"{escape(trained)}: {result.bytes / 1e6:.1f} MB", highlight=False)
    console.print(escape(str(result.out)), highlight=False)
