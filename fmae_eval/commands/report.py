"""`fmae report`: one self-contained HTML page comparing runs overall and per slice."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import (
    CitiesOption,
    DataSplitOption,
    DbOption,
    HorizonsOption,
    KOption,
    MetricFamiliesOption,
    MissThresholdOption,
    OwnScenariosOption,
    WhereOption,
    metric_choice,
    selection,
)
from fmae_eval.defaults import (
    REPORT_DRILL_ROWS,
    REPORT_GALLERY_SAMPLE,
    REPORT_GALLERY_WORST,
    REPORT_WORST_TABLE_ROWS,
)
from fmae_eval.progress import rate_progress


def report(
    db: DbOption,
    run: Annotated[list[str], typer.Option("--run", help="Run to report; repeat to compare runs (differences are "
                                           "to the --baseline, the worst scenarios the --focus run's).")],
    out: Annotated[Path, typer.Option("--out", help="The HTML file to write, e.g. report.html.", dir_okay=False)],
    baseline: Annotated[Optional[str], typer.Option("--baseline", metavar="RUN", help="The run every difference is to, one of --run "
                                                 "(default: the constant-velocity run given, else the first run).",
                                                 show_default=False)] = None,
    focus: Annotated[Optional[str], typer.Option("--focus", metavar="RUN", help="The run whose worst scenarios fill the worst table "
                                              "and the gallery, one of --run (default: the first run that is not "
                                              "the baseline).", show_default=False)] = None,
    worst: Annotated[int, typer.Option("--worst", help="Worst scenarios of the focus run drawn in the gallery.",
                                       min=0, max=200)] = REPORT_GALLERY_WORST,
    sample: Annotated[int, typer.Option("--sample", help="Scenarios drawn at random for the gallery (from the "
                                        "other scored ones).", min=0, max=200)] = REPORT_GALLERY_SAMPLE,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the gallery's random sample.")] = 0,
    worst_rows: Annotated[int, typer.Option("--worst-rows", help="Rows of the worst-scenarios table.",
                                            min=1, max=10_000)] = REPORT_WORST_TABLE_ROWS,
    drill_rows: Annotated[int, typer.Option("--drill-rows", help="Worst-table rows whose scenes the page holds for "
                                            "its drill-down (a click on a row opens it; the gallery's always are).",
                                            min=0, max=10_000)] = REPORT_DRILL_ROWS,
    train_run: Annotated[list[str], typer.Option("--train-run", help="Training run to chart (repeatable), besides "
                                                 "those found behind the runs' checkpoints.")] = [],
    city_group: Annotated[list[str], typer.Option("--city-group", help="City group for the city_group slice, "
                                                  "NAME=city,city (repeatable); default: the paper's two.")] = [],
    data_split: DataSplitOption = None,
    cities: CitiesOption = None,
    where: WhereOption = None,
    own_scenarios: OwnScenariosOption = False,
    families: MetricFamiliesOption = None,
    ks: KOption = None,
    horizons: HorizonsOption = None,
    miss_threshold: MissThresholdOption = None,
) -> None:
    """Write one self-contained HTML report (no server, nothing loaded at view time).

    It compares the runs overall and for every slice (city, city group, object type, trajectory
    type, difficulty), one table per metric with slice values as rows and runs as columns, with counts
    and differences to the baseline (--baseline; default: the constant-velocity run given, else the
    first), charts the metrics, shows the training curves of the runs' training (when recorded in this
    database), each run's minFDE6 CDF and miss rate against the threshold (0.5 to 5 m), a table of the
    focus run's worst scenarios (--focus; default: the first run that is not the baseline; filter it by
    city, object type or id) and a gallery of its worst and of a random sample with every run's forecast
    drawn (checkboxes hide a run). A click on a worst-table row or a picture opens the scenario: its map,
    every run's modes with their probabilities, the ground truth and each run's metrics.
    Tables sort by a click on their heading; scenario ids can be pasted into `fmae viz scenario`.
    Multi-agent runs (each run's task is read from the database) get a part of the page of their own,
    with their task's metrics (AvgMinFDE6, ActorMR6, ...), worst scenarios by AvgMinFDE6 and joint worlds
    drawn across every scored track; --baseline and --focus apply to the part of the run they name.
    The numbers are those of `fmae metrics --split SLICE --format json`: several runs are compared
    on the scenarios they all scored (the worst table and the gallery too; --own-scenarios: each on
    all of its own, without differences), of those --data-split, --cities and --where choose.

    --metrics FAMILIES (with --k, --horizons, --miss-threshold, as `fmae metrics` takes them) adds a "Metric
    families" section: per slice a pivot table of each chosen family's metrics, with intervals where the metric
    has one and differences to the baseline, and with calibration the reliability diagrams of `fmae viz
    reliability`. A family the runs' task does not score is left out of them with a note.
    """
    from fmae_eval import api

    progress = rate_progress("steps", err_console)  # shown once the options are checked
    tasks = []

    def start(total: int | None) -> None:
        if not tasks:
            progress.start()
            tasks.append(progress.add_task("report", total=None))
        progress.update(tasks[0], total=total)

    with user_errors():
        try:
            chosen = selection(data_split, cities, where)
            family_names, k_values, horizons_s = metric_choice(families, ks, horizons)
            result = api.report(db, run, out, city_groups=city_group or None, gallery_worst=worst,
                                gallery_sample=sample, seed=seed, worst_rows=worst_rows, train_runs=train_run,
                                split=chosen.split, cities=chosen.cities, where=chosen.where,
                                common=not own_scenarios, baseline=baseline, focus=focus, drill_rows=drill_rows,
                                families=family_names, k=k_values, horizons=horizons_s, miss_threshold=miss_threshold,
                                on_start=start, on_step=lambda: progress.advance(tasks[0]))
        finally:
            progress.stop()
    for line in result.notes:
        err_console.print(line, highlight=False, markup=False)
    trained = f"; training curves of {', '.join(result.training_runs)}" if result.training_runs else ""
    err_console.print(f"report of {result.scored:,} scored scenarios, {result.gallery} drawn in the gallery"
                      f"{escape(trained)}: {result.bytes / 1e6:.1f} MB", highlight=False)
    console.print(escape(str(result.out)), highlight=False)
