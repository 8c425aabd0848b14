"""`fmae metrics`: the leaderboard metrics of one or more runs, overall or by slice."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import pyarrow as pa
import typer
from rich import box
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.commands.options import (
    DEFAULT_TASK,
    CitiesOption,
    DataSplitOption,
    ForceOption,
    HorizonsOption,
    KOption,
    MetricFamiliesOption,
    MissThresholdOption,
    OwnScenariosOption,
    ReadDbOption,
    Task,
    TaskOption,
    WhereOption,
    metric_choice,
    selection,
)
from fmae_eval.constants import AV2_MAX_SCORED_MODES
from fmae_eval.database.db import Database
from fmae_eval.defaults import (
    BOOTSTRAP_CONFIDENCE,
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    METRICS_DEFAULT_RUNS_MAX,
    MIN_INTERVAL_SCENARIOS,
)
from fmae_eval.output import OutputFormat, emit, print_wide
from fmae_eval.tasks import TASKS
from fmae_eval.vocabulary import (
    METRICS,
    SLICE_NAMES,
    TABLE_CAPTIONS,
    Metric,
    MetricChoice,
    metric_names,
)

# `--by`: what the metrics are grouped by, the slices of fmae_eval/vocabulary.py
Slice = enum.Enum("Slice", {name: name for name in SLICE_NAMES}, type=str)
SLICE_METAVAR = "[" + "|".join(SLICE_NAMES) + "]"


SLICE_HINT = ("to score only some scenarios use --data-split val, --cities or --where \"split = 'val'\" "
              "(the data split is --data-split here)")


def parse_slice(value: str) -> str:
    """The slice `--by`/`--split` names (one, or two comma-separated: "source,city"); anything else (a data
    split such as 'val') fails with a hint naming the filter flags, exit 2."""
    keys = [k.strip() for k in value.split(",")]
    if len(keys) == 1 and keys[0] in SLICE_NAMES:
        return keys[0]
    if len(keys) == 2 and all(k in SLICE_NAMES and k != "overall" for k in keys) and keys[0] != keys[1]:
        return ",".join(keys)
    if len(keys) == 1:
        fail(f"--by/--split {escape(repr(value))} is not a slice: here --split picks the slice the metrics are "
             f"grouped by ({', '.join(SLICE_NAMES)}), not the data split; {SLICE_HINT}")
    fail(f"--by/--split {escape(repr(value))}: give one slice or two different ones, comma-separated (e.g. "
         f"source,city), of {', '.join(n for n in SLICE_NAMES if n != 'overall')}")
    raise AssertionError("fail() exits")  # pragma: no cover

SHORT_NAMES = {m.name: m.short for m in METRICS}
CAPTIONS = {task: TABLE_CAPTIONS[task.value] for task in Task}
_FAMILY_CAPTION = ("K@Ns: best of the K most probable modes (lowest FDE at N s of the future) over the first N s; "
                   "MR over --miss-threshold (suffix _Xm when not 2 m); bADEK/bFDEK = brier-minADE/FDE at K")
_DRIVABLE_CAPTION = ("DAknown = share of scenarios with a drivable area and a vehicle-like focal track; offK / offMK = "
                     "share of those whose K most likely modes leave it (any mode / the modes' mean share); "
                     "docs/drivable-area.md")
def _interval_caption(task: Task, resamples: int, seed: int, runs: int) -> str:
    """The table's caption: the task's, and what the intervals' marks mean."""
    if not resamples:
        return CAPTIONS[task] + "\nno intervals (--resamples 0): differences are not coloured"
    if not TASKS[task.value].intervals:
        return CAPTIONS[task] + f"\nno intervals: the {task.value} task's mAP is not a mean over scenarios"
    marks = ("; * the paired interval of the difference excludes 0 (coloured: green better, red worse)"
             if runs > 1 else "")
    return (CAPTIONS[task] + f"\n± half the {BOOTSTRAP_CONFIDENCE:.0%} bootstrap interval over scenarios "
            f"({resamples} resamples, seed {seed}){marks}; † under {MIN_INTERVAL_SCENARIOS} scenarios: too small, "
            "not coloured")


def _cell(value: float, lo: float | None, hi: float | None, sign: str = "") -> str:
    """A value with ± half its interval's width (the interval itself, which need not be symmetric, is in csv/json)."""
    text = f"{value:{sign}.3f}"
    return text if lo is None or hi is None else f"{text} ±{(hi - lo) / 2:.3f}"


def _comparison_table(result: pa.Table, slice_name: str, runs: list[str], task: Task = DEFAULT_TASK,
                      baseline: str | None = None, resamples: int = 0, seed: int = BOOTSTRAP_SEED,
                      differences: bool = True, chosen: tuple[Metric, ...] | None = None) -> Table:
    """Each run per slice value (`slice_name`: one slice or two, "source,city"); the other runs show their
    difference to the baseline below each value, with its paired interval where the table has them
    (coloured only where the interval excludes 0), unless `differences` is False (runs scored on
    different scenarios: the title says the rows are not comparable). `chosen`: the metrics of --metrics/--k/
    --horizons (None: the task's leaderboard)."""
    spec = TASKS[task.value]
    baseline = baseline or runs[0]
    keys = [] if slice_name == "overall" else slice_name.split(",")
    title = spec.qualified("metrics" if not keys else f"metrics by {', '.join(keys)}")
    if not differences:
        title += " (each run on its own scenarios: not comparable)"
    caption = _interval_caption(task, resamples, seed, len(runs))
    if chosen is not None:
        caption += "\n" + _FAMILY_CAPTION
        if any(m.name == "drivable_known" for m in chosen):
            caption += "\n" + _DRIVABLE_CAPTION
    table = Table(title=title, header_style="bold", box=box.SIMPLE_HEAD, padding=(0, 0, 0, 2),
                  caption=caption, caption_justify="left")
    metric_columns = metric_names(task.value) if chosen is None else [m.name for m in chosen]
    shorts = SHORT_NAMES if chosen is None else {**SHORT_NAMES, **{m.name: m.short for m in chosen}}
    counts = list(spec.count_columns)
    key_columns = keys
    shown_run = len(runs) > 1
    intervals = f"{metric_columns[0]}_lo" in result.column_names
    for name in key_columns:
        table.add_column(name, no_wrap=True)
    if shown_run:
        table.add_column("run", no_wrap=True)
    for name in counts:
        table.add_column(name, justify="right", no_wrap=True)
    for name in metric_columns:
        table.add_column(shorts[name], justify="right", no_wrap=True)
    rows = result.to_pylist()
    first = {tuple(r[k] for k in key_columns): r for r in rows if r["run"] == baseline}
    for row in rows:
        key = tuple(row[k] for k in key_columns)
        base = first.get(key) if differences else None
        compared = base is not None and row["run"] != baseline
        small = intervals and (row["count"] < MIN_INTERVAL_SCENARIOS
                               or (compared and (row.get("paired") or 0) < MIN_INTERVAL_SCENARIOS))
        # run names and slice values are data: plain Text, never read as markup ("[/u]" is a city)
        cells = [Text(str(v)) for v in key] + ([Text(str(row["run"]))] if shown_run else [])
        cells += [Text(str(row[c]) + (" †" if small and c == "count" else "")) for c in counts]
        for metric in metric_columns:
            text = Text(_cell(row[metric], row.get(f"{metric}_lo"), row.get(f"{metric}_hi")))
            if compared:
                assert base is not None
                if intervals and f"{metric}_diff" in row:  # a metric without interval (ECE): the plain difference
                    delta, lo, hi = (row[f"{metric}_diff{end}"] for end in ("", "_lo", "_hi"))
                else:
                    delta, lo, hi = row[metric] - base[metric], None, None
                if delta is None:
                    text.append("\n-")
                    cells.append(text)
                    continue
                sure = lo is not None and hi is not None and (lo > 0 or hi < 0)
                colour = ("green" if delta < 0 else "red") if sure and not small else "white"
                text.append("\n" + _cell(delta, lo, hi, "+") + ("*" if sure else " " if intervals else ""),
                            style=colour)
            cells.append(text)
        table.add_row(*cells)
    return table


def metrics(
    db: ReadDbOption,
    run: Annotated[list[str], typer.Option("--run", help="Run to score; repeat to compare runs (differences are to "
                                           "--baseline, default the first). Left out: every run of the task, when "
                                           f"there are at most {METRICS_DEFAULT_RUNS_MAX} (`fmae runs` lists them).")] = [],
    split: Annotated[str, typer.Option(
        "--by", "--split", metavar=SLICE_METAVAR, help="Slice the scenarios by this, or by two slices at once, "
        "comma-separated (e.g. source,city). --by and --split are the same option; --split is kept for the scripts "
        "that already use it (it is the slice, not the data split: that is --data-split).",
        show_default=True)] = "overall",
    city_group: Annotated[
        list[str],
        typer.Option("--city-group", help="City group for --by city_group, as NAME=city,city (repeatable); "
                     "default: the paper's miami+pittsburgh+austin vs dearborn+palo-alto+washington-dc."),
    ] = [],
    data_split: DataSplitOption = None,
    cities: CitiesOption = None,
    where: WhereOption = None,
    own_scenarios: OwnScenariosOption = False,
    fmt: Annotated[OutputFormat, typer.Option("--format", help="Output format.")] = OutputFormat.table,
    out: Annotated[Optional[Path], typer.Option(help="Write the result to this file.", dir_okay=False)] = None,
    baseline: Annotated[Optional[str], typer.Option(
        "--baseline", metavar="RUN", help="The run the differences refer to (one of --run; default: the first).")] = None,
    resamples: Annotated[int, typer.Option(
        "--resamples", min=0, help="Bootstrap resamples per confidence interval (0: no intervals).",
        show_default=True)] = BOOTSTRAP_RESAMPLES,
    seed: Annotated[int, typer.Option("--seed", min=0, help="The bootstrap's seed.", show_default=True)] = BOOTSTRAP_SEED,
    task: TaskOption = DEFAULT_TASK,
    force: ForceOption = False,
    families: MetricFamiliesOption = None,
    ks: KOption = None,
    horizons: HorizonsOption = None,
    miss_threshold: MissThresholdOption = None,
) -> None:
    """Score runs with the Argoverse 2 leaderboard metrics, computed in SQL (queries/metrics.sql).

    minADE/minFDE/MR at K=1 (most probable mode) and K=6 (the mode with the smallest final
    error), and brier-minFDE at K=6; MR counts final errors over 2.0 m. Scenarios without
    ground truth are left out and counted in a note.

    Several runs are scored on the scenarios they all scored, so that their differences compare
    like with like; stderr says how many each run has and how many were left out (--own-scenarios:
    each run on all of its own, without differences). --data-split, --cities and --where choose the
    scenarios first, as on `fmae predict`.

    --task multi-agent (queries/multiagent_metrics.sql): the multi-agent leaderboard's
    AvgMinADE6, AvgMinFDE6, ActorMR6 and AvgBrierMinFDE6 over every scored track, at the joint
    world with the smallest average final error; a scenario is scored when all its scored tracks
    have a full future. Every run must be of the task asked for.

    Every value gets a 95 % confidence interval, a Poisson percentile bootstrap over the slice
    value's scenarios (--resamples, --seed), and every difference to --baseline a paired one (each
    scenario weighted the same for both runs): the table shows ± half the interval and marks with * a
    difference whose interval excludes 0 (only those are coloured; slice values of fewer than 30
    scenarios are marked † and never coloured); csv/json/parquet carry METRIC_lo/_hi and
    METRIC_diff/_diff_lo/_diff_hi.

    Beyond the leaderboard (single-agent): --metrics horizons gives minADE/minFDE/MR of each --k at each
    --horizons (minFDE6@3s: the best of the 6 most probable modes by FDE at 3 s, its error at 3 s; MR
    over --miss-threshold), --metrics brier brier-minADE/brier-minFDE of each --k (brier_minADE6), e.g.
    `--metrics leaderboard,horizons,brier --k 1,3,6 --horizons 1,3,6`, --metrics drivable the share of
    scenarios whose forecasts leave the drivable area (offroad1, offroad6, offroad_modes6; scenarios without
    drivable areas are unknown: docs/drivable-area.md); each with its interval, on every slice and filter.
    --metrics calibration (both tasks): ECE_best / ECE_hit, the expected calibration
    error of the mode (joint-world) probabilities in 10 bins (no interval); --metrics overlap
    (single-agent): OverlapRate1; --metrics collisions (multi-agent): ActorCR6, av2's world collisions at
    the best world (docs/calibration-collisions.md). --by actor_type: multi-agent metrics by each scored
    actor's own type (actor-level averages).
    """
    from fmae_eval import api

    slice_name = parse_slice(split)
    chosen = selection(data_split, cities, where)
    family_names, k_values, horizons_s = metric_choice(families, ks, horizons)
    with user_errors(interrupted="nothing was written"):
        database = Database(db)
        runs = list(run)
        if not runs:
            runs = api.default_runs(database, task.value)
            err_console.print(f"note: no --run given: scoring every {task.value} run ({', '.join(runs)})",
                              highlight=False, markup=False)
        if out is not None:
            database.refuse_as_output(out, force=force)
        scores = api.metrics(database, runs, by=slice_name, city_groups=city_group or None, task=task.value,
                             split=chosen.split, cities=chosen.cities, where=chosen.where,
                             common=not own_scenarios, baseline=baseline, resamples=resamples, seed=seed,
                             families=family_names, k=k_values, horizons=horizons_s, miss_threshold=miss_threshold)
        result, coverage = scores.table, scores.coverage
        choice = MetricChoice.from_options(family_names, k_values, horizons_s, miss_threshold)
        shown = None if choice is None else choice.metrics(task.value)
        if fmt is OutputFormat.table and out is None:
            table = _comparison_table(result, slice_name, runs, task, baseline, resamples, seed,
                                      differences=scores.scenarios.comparable, chosen=shown)
            print_wide(console, table)  # never squeeze numbers into ellipses
        else:
            emit(result, fmt, out, console)
        for line in scores.scenarios.notes():
            err_console.print(line, highlight=False, markup=False)
        for c in coverage:
            if c.modes < AV2_MAX_SCORED_MODES:
                has = f"{c.modes} {TASKS[task.value].forecast_word}" + ("s" if c.modes > 1 else "")
                err_console.print(f"note: run {c.run} has {has}: its K=6 metrics are over {has}", highlight=False,
                                  markup=False)
            if c.predicted > c.scored:
                err_console.print(
                    f"note: run {c.run}: {c.predicted - c.scored} of {c.predicted} scenarios have no ground truth"
                    + TASKS[task.value].unscored_note
                    + " and are not scored", highlight=False, markup=False
                )
