"""What fmae draws: `report`, the self-contained HTML page comparing runs, the figures `viz_scenario`,
`viz_reconstruct`, `viz_metrics`, `viz_worst` and `viz_training` (PNG or SVG by the suffix of `out`, each
read through one read-only connection, drawn after closing it and written atomically) and the animation
`viz_animate` (GIF or MP4); what `fmae report` and `fmae viz scenario|animate|reconstruct|metrics|worst|training`
run. Every run keeps one colour in all of them (`fmae_eval.viz.colors`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import pyarrow as pa

from fmae_eval.api.scores import metrics, selection
from fmae_eval.database.db import Database
from fmae_eval.defaults import (
    REPORT_DRILL_ROWS,
    REPORT_GALLERY_SAMPLE,
    REPORT_GALLERY_WORST,
    REPORT_WORST_TABLE_ROWS,
)
from fmae_eval.errors import FmaeError
from fmae_eval.tasks import SINGLE_AGENT

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from fmae_eval.models import PretrainModel
    from fmae_eval.report import ReportResult

CityGroups = Sequence[str | tuple[str, Sequence[str]]]


def _city_groups(city_groups: CityGroups | None) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """Groups as "name=city,city" or (name, cities); None: the paper's two (as `metrics` takes them)."""
    from fmae_eval.metrics import DEFAULT_CITY_GROUPS, parse_city_group

    if city_groups is None:
        return DEFAULT_CITY_GROUPS
    return tuple(parse_city_group(g) if isinstance(g, str) else (g[0], tuple(g[1])) for g in city_groups)


def report(db: str | Path | Database, runs: Sequence[str], out: str | Path, *, city_groups: CityGroups | None = None,
           gallery_worst: int = REPORT_GALLERY_WORST, gallery_sample: int = REPORT_GALLERY_SAMPLE, seed: int = 0,
           worst_rows: int = REPORT_WORST_TABLE_ROWS, train_runs: Sequence[str] = (),
           split: str | None = None, cities: Sequence[str] = (), where: str | None = None, common: bool = True,
           baseline: str | None = None, focus: str | None = None, drill_rows: int = REPORT_DRILL_ROWS,
           families: Sequence[str] | None = None, k: Sequence[int] | None = None,
           horizons: Sequence[float] | None = None, miss_threshold: float | None = None,
           on_start: Callable[[int | None], None] | None = None,
           on_step: Callable[[], None] | None = None) -> "ReportResult":
    """`fmae report`: one self-contained HTML page at `out` comparing `runs` of `db` overall and for every
    slice, with the training curves of `train_runs` and of those behind the runs' checkpoints, a table of
    the focus run's `worst_rows` worst scenarios and a gallery of its `gallery_worst` worst and of
    `gallery_sample` others drawn at random (`seed`).

    `baseline`: the run every difference is to (default: the first constant-velocity run of `runs`, by
    runs.kind, else the first run); `focus`: the run whose worst scenarios are shown (default: the first
    run that is not the baseline; the only run when there is one). The page states both.
    Runs of several tasks (runs.task) make one part of the page per task (fmae_eval/report/sections.py),
    each with its own roles (`baseline` and `focus` apply to the part of the run they name), its task's
    metrics, rank metric and scenes.
    `drill_rows`: the worst table's first rows whose scenes the page holds for its drill-down (the gallery's
    always are).

    `city_groups`: for the city_group slice, as `metrics` takes them (None: the paper's two). `split`,
    `cities`, `where`, `common`: the scenarios, as `metrics` takes them: several runs are compared on the
    scenarios they all scored (the worst table and the gallery are of those too) unless `common=False`.
    `families`, `k`, `horizons`, `miss_threshold`: the metric families shown beyond the leaderboard, as `metrics`
    takes them (`fmae report --metrics/--k/--horizons/--miss-threshold`; docs/report.md "Metric families"): per
    slice a pivot table of each of their metrics, the calibration family's reliability diagrams; a family the
    runs' task does not score is left out of them with a note (in the result's `notes`).
    `on_start(None)` is called once the options are checked, then `on_start(total)` with the number of
    steps (again once the gallery is chosen), `on_step()` after each. Raises FmaeError for an `out` that is not an .html file, a database that
    cannot be opened, unknown runs, a `baseline` or `focus` that is not one of `runs`, or a family, K, horizon
    or miss threshold `metrics` refuses."""
    from fmae_eval.report import ReportConfig, build_report
    from fmae_eval.report.collect import check_roles
    from fmae_eval.report.families import check_choice
    from fmae_eval.vocabulary import MetricChoice

    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise FmaeError(f"--out {out}: the report is an HTML file; give a name ending in .html")
    check_roles(tuple(runs), baseline, focus)
    choice = MetricChoice.from_options(families, k, horizons, miss_threshold)
    if choice is not None:
        check_choice(choice)
    config = ReportConfig(runs=tuple(runs), city_groups=_city_groups(city_groups), gallery_worst=gallery_worst,
                          gallery_sample=gallery_sample, seed=seed, worst_rows=worst_rows, train_runs=tuple(train_runs),
                          selection=selection(split, cities, where), common=common, baseline=baseline, focus=focus,
                          drill_rows=drill_rows, choice=choice)
    database = (db if isinstance(db, Database) else Database(db)).require()
    if on_start is not None:
        on_start(None)
    return build_report(database, config, out, on_start=on_start, on_step=on_step)


@dataclass(frozen=True)
class ScenarioFigure:
    """`viz_scenario`'s figure: the file written, the runs drawn, and those of them without a forecast
    for the scenario (drawn without it)."""

    out: Path
    runs: tuple[str, ...]
    without: tuple[str, ...]


def _figure_database(db: str | Path | Database, out: Path) -> Database:
    """The database (which must exist) and a check that `out` is a figure file that is not the database."""
    from fmae_eval.viz.output import figure_format

    database = (db if isinstance(db, Database) else Database(db)).require()
    database.refuse_as_output(out)
    figure_format(out)
    return database


def viz_scenario(db: str | Path | Database, scenario_id: str, out: str | Path, *,
                 runs: Sequence[str] = ()) -> ScenarioFigure:
    """`fmae viz scenario`: one scenario of `db` drawn to `out`: lanes, every agent's history, the focal
    track with its ground-truth future and the modes of each of `runs` (default: every run with a
    forecast for it, oldest first), its legend giving each run's minFDE6 and minADE6 there.

    Runs of the multi-agent task (as the runs table records it: no task to give) are drawn one panel
    each: every scored track with its ground truth, each joint world across them in a colour of its
    own, its probability in the legend, the best world marked, the panel titled with the run's
    AvgMinFDE6 and AvgMinADE6. Without `runs`: the single-agent runs with a forecast for the scenario,
    else the multi-agent ones (the first task of `fmae_eval.tasks.TASKS` that has one).

    Raises FmaeError for an unknown scenario or run, runs of two tasks, an `out` that is not .png / .svg
    or is the database."""
    from fmae_eval.viz.colors import run_colors
    from fmae_eval.viz.data import check_scenario_runs, load_scene, scene_runs
    from fmae_eval.viz.output import save_figure
    from fmae_eval.viz.scenes import scenario_figure

    out = Path(out)
    database = _figure_database(db, out)
    with database.reader() as con:
        task, drawn = scene_runs(con, scenario_id, runs)
        without = check_scenario_runs(con, scenario_id, drawn, task)
        scene = load_scene(con, scenario_id, drawn, task=task)
        colors = run_colors(con, drawn).runs
    return ScenarioFigure(save_figure(scenario_figure(scene, drawn, colors=colors), out), tuple(drawn),
                          tuple(without))


@dataclass(frozen=True)
class Animation:
    """`viz_animate`'s animation: the file written, its frames, the runs drawn and those of them without a
    forecast for the scenario."""

    out: Path
    frames: int
    runs: tuple[str, ...]
    without: tuple[str, ...]


def viz_animate(db: str | Path | Database, scenario_id: str, out: str | Path, *, runs: Sequence[str] = (),
                fps: int = 10, stride: int = 1, on_start: Callable[[int], None] | None = None,
                on_progress: Callable[[int], None] | None = None) -> Animation:
    """`fmae viz animate`: one scenario of `db` played at `out` (GIF, or MP4 where ffmpeg is installed, by
    the suffix): every agent through the history, then the future with the ground truth and each of
    `runs`' modes growing step by step (default runs: every run with a forecast for it, oldest first), at
    `fps` frames per second, one frame every `stride` timesteps (the last held a moment).

    Runs of the multi-agent task (as the runs table records it: no task to give) are played one panel
    each, as `viz_scenario` draws them: every scored track through its history, then each joint world
    growing across them in a colour of its own (the best world marked, each world's probability in
    the legend) under every scored track's ground truth. Without `runs`: the runs of the first task
    (in `fmae_eval.tasks.TASKS` order) with a forecast for the scenario.

    Raises FmaeError for an unknown scenario or run, runs of two tasks, an `out` that is not .gif / .mp4 (or .mp4 without
    ffmpeg) or is the database, a `fps` or `stride` below the least. `on_start(total)` is told how many
    frames will be drawn, `on_progress(1)` as each is."""
    from fmae_eval.viz.animate import animation_steps, animation_writer, write_animation
    from fmae_eval.viz.colors import run_colors
    from fmae_eval.viz.data import check_scenario_runs, load_scene, scene_runs

    out = Path(out)
    database = (db if isinstance(db, Database) else Database(db)).require()
    database.refuse_as_output(out)
    animation_writer(out)
    animation_steps(stride)
    if fps <= 0:
        raise FmaeError(f"--fps {fps}: give a positive number of frames per second")
    with database.reader() as con:
        task, drawn = scene_runs(con, scenario_id, runs)
        without = check_scenario_runs(con, scenario_id, drawn, task)
        scene = load_scene(con, scenario_id, drawn, task=task)
        colors = run_colors(con, drawn).runs
    if on_start is not None:
        on_start(len(animation_steps(stride)))
    frames = write_animation(scene, out, colors, fps=fps, stride=stride,
                             on_frame=None if on_progress is None else (lambda: on_progress(1)))
    return Animation(out, frames, tuple(drawn), tuple(without))


def viz_reconstruct(db: str | Path | Database, checkpoint: str | Path, scenario_id: str, out: str | Path, *,
                    seed: int = 0) -> Path:
    """`fmae viz reconstruct`: the paper's Figure 1 for one scenario of `db` at `out`: the original scene,
    the masked input the encoder of the pre-training `checkpoint` sees and its reconstruction (the random
    mask from `seed`), in the scenario's local frame. Returns `out`.

    Raises FmaeError for a checkpoint that is not a pre-training one, an unknown scenario, or an `out`
    that is not .png / .svg or is the database or the checkpoint."""
    from fmae_eval.features import extract_features
    from fmae_eval.models.checkpoint import load_model
    from fmae_eval.models.kinds import MODEL_KINDS
    from fmae_eval.viz.output import save_figure
    from fmae_eval.viz.reconstruct import reconstruct as run_model
    from fmae_eval.viz.reconstruct import reconstruction_figure

    out, checkpoint = Path(out), Path(checkpoint)
    database = _figure_database(db, out)
    database.refuse_as_output(out, inputs=(checkpoint,))
    model, info = load_model(checkpoint)
    if not MODEL_KINDS[info.model_kind].pretraining:
        raise FmaeError(f"{checkpoint}: a {info.model_kind} checkpoint has no decoder to reconstruct with; give "
                        "a pre-training checkpoint (`fmae train pretrain` writes runs/NAME/best.ckpt)")
    with database.reader() as con:
        if not con.execute("select count(*) from scenarios where scenario_id = ?", [scenario_id]).fetchall()[0][0]:
            raise FmaeError(f"no scenario {scenario_id} in the database")
        sample = extract_features(con, [scenario_id])[0]
    result = run_model(cast("PretrainModel", model), sample, seed)  # checked: a pretrain checkpoint
    return save_figure(reconstruction_figure(result, checkpoint.name), out)


def viz_metrics(db: str | Path | Database, runs: Sequence[str], out: str | Path, *, by: str = "city",
                city_groups: CityGroups | None = None, split: str | None = None, cities: Sequence[str] = (),
                where: str | None = None, common: bool = True, families: Sequence[str] | None = None,
                k: Sequence[int] | None = None, horizons: Sequence[float] | None = None,
                miss_threshold: float | None = None, on_note: Callable[[str], None] | None = None) -> Path:
    """`fmae viz metrics`: grouped bars of minADE6, minFDE6 and MR6 (multi-agent runs: AvgMinADE6,
    AvgMinFDE6 and ActorMR6; the task is the runs', as the runs table records it) of `runs` per value of the slice `by`
    (or of two, "source,city": one bar group per pair) (one colour per run, each value's scenario count
    under it, each bar's 95 % bootstrap interval as a whisker) at `out`: the numbers of `metrics`, with
    its scenarios (`split`, `cities`, `where`, `common`: several runs on the scenarios they all scored;
    `on_note(line)` is told what `metrics` says of them).
    `city_groups` as `metrics` takes them. `families`, `k`, `horizons`, `miss_threshold` as `metrics` takes
    them (`fmae viz metrics --metrics ...`): the chosen families' metrics, a panel each (with the leaderboard:
    the three above first), whiskers where a metric has an interval. Returns `out`.

    Raises FmaeError for unknown runs, runs of two tasks, runs without a scored scenario, a family the runs'
    task does not score (or a K, horizon or threshold `metrics` refuses), or an `out` that is not .png / .svg
    or is the database."""
    from fmae_eval.viz.output import save_figure

    out = Path(out)
    database = _figure_database(db, out)
    figure = metrics_figure(database, runs, by=by, city_groups=city_groups, split=split, cities=cities,
                            where=where, common=common, families=families, k=k, horizons=horizons,
                            miss_threshold=miss_threshold, on_note=on_note)
    return save_figure(figure, out)


def metrics_figure(db: str | Path | Database, runs: Sequence[str], *, by: str = "city",
                   city_groups: CityGroups | None = None, split: str | None = None, cities: Sequence[str] = (),
                   where: str | None = None, common: bool = True, families: Sequence[str] | None = None,
                   k: Sequence[int] | None = None, horizons: Sequence[float] | None = None,
                   miss_threshold: float | None = None,
                   on_note: Callable[[str], None] | None = None) -> "Figure":
    """The matplotlib figure `viz_metrics` writes (the same arguments, no file): each panel's gid is
    ``metric:NAME``, each run's bars in it ``run:RUN`` (their heights the values of `metrics`)."""
    from fmae_eval.metrics import runs_task
    from fmae_eval.viz.charts import chart_metrics, metrics_chart
    from fmae_eval.viz.colors import run_colors
    from fmae_eval.vocabulary import MetricChoice

    database = (db if isinstance(db, Database) else Database(db)).require()
    with database.reader() as con:
        task = runs_task(con, runs)
    scores = metrics(database, runs, by=by, city_groups=city_groups, split=split, cities=cities, where=where,
                     common=common, task=task.name, families=families, k=k, horizons=horizons,
                     miss_threshold=miss_threshold)
    choice = MetricChoice.from_options(families, k, horizons, miss_threshold)
    result = scores.table
    if result.num_rows == 0:
        raise FmaeError(f"no scored scenario in run(s) {', '.join(runs)} (none has ground truth)")
    for line in scores.scenarios.notes():
        if on_note is not None:
            on_note(line)
    keys = by.split(",")
    if len(keys) > 1:  # one bar group per pair of values, labelled "av2 / miami"
        name = " / ".join(keys)
        pairs = [f"{a} / {b}" for a, b in zip(result.column(keys[0]).to_pylist(), result.column(keys[1]).to_pylist())]
        result = result.drop_columns(keys).append_column(name, pa.array(pairs, pa.string()))
        by = name
    note = "" if scores.scenarios.comparable else "each run on its own scenarios: not comparable"
    with database.reader() as con:
        colors = run_colors(con, list(runs)).runs
    return metrics_chart(result, by, list(runs), colors, note=note, task=task,
                         metrics=None if choice is None else chart_metrics(task, choice))


def viz_worst(db: str | Path | Database, run: str, out: str | Path, *, n: int = 12, by: str | None = None,
              split: str | None = None, cities: Sequence[str] = (), where: str | None = None,
              on_start: Callable[[int], None] | None = None,
              on_progress: Callable[[int], None] | None = None) -> list[Path]:
    """`fmae viz worst`: a contact sheet of the `n` worst scenarios of `run` by the per-scenario metric `by`
    (highest first; default: the rank metric of the run's task, minFDE6, or AvgMinFDE6 for a multi-agent
    run, whose scenes show every scored track and the joint worlds), each panel captioned with its rank,
    scenario id, city and the metric.

    `out` FILE.png or FILE.svg: the sheet alone; any other path: a folder with the sheet (worst.png) and one
    figure per scenario. `split`, `cities`, `where`: only those scenarios (as `metrics` takes them).
    `on_start(total)` is told how many scenes will be read, `on_progress(k)` as each k are. Returns the
    files written. Raises FmaeError for an unknown run, a `by` that is no metric of its task, one without a
    scored scenario (of the filter), a filter no scenario matches, or an `out` that is the database or a
    file that is no figure."""
    from fmae_eval.features.fetch import storage_ranges
    from fmae_eval.metrics import comparison_scenarios, runs_task
    from fmae_eval.viz.colors import run_colors
    from fmae_eval.viz.data import load_scene, worst_scenarios
    from fmae_eval.viz.output import FIGURE_FORMATS, save_figure
    from fmae_eval.viz.scenes import contact_sheet, scenario_figure

    out = Path(out)
    sheet = out.suffix.lower() in FIGURE_FORMATS
    database = (db if isinstance(db, Database) else Database(db)).require()
    database.refuse_as_output(out)
    if not sheet and out.exists() and not out.is_dir():
        raise FmaeError(f"--out {out}: exists and is not a folder; give FILE.png, FILE.svg or a folder")
    with database.reader() as con:
        task = runs_task(con, [run]).drawable()
        by = by or task.rank_metric
        ids, _ = comparison_scenarios(con, [run], task.name, selection=selection(split, cities, where),
                                      database=str(database))
        chosen = worst_scenarios(con, run, by, n, scenarios=ids, task=task).to_pylist()
        if not chosen:
            raise FmaeError(f"run {run} has no scored scenario (none has ground truth)")
        ranges = storage_ranges(con)
        colors = run_colors(con, [run]).runs
        if on_start is not None:
            on_start(len(chosen))
        scenes = []
        for row in chosen:
            scenes.append(load_scene(con, row["scenario_id"], [run], ranges, task=task))
            if on_progress is not None:
                on_progress(1)
    captions = [f"#{i + 1} {r['scenario_id']}\n{r['city']} · {by} {r['value']:.2f}" for i, r in enumerate(chosen)]
    figure = contact_sheet(scenes, captions, f"the {len(scenes)} worst scenarios of run {run} by {by}", [run],
                           colors=colors)
    if sheet:
        return [save_figure(figure, out)]
    out.mkdir(parents=True, exist_ok=True)
    written = [save_figure(figure, out / "worst.png")]
    for i, scene in enumerate(scenes):
        written.append(save_figure(scenario_figure(scene, [run], colors=colors),
                                   out / f"{i + 1:02d}-{scene.scenario_id}.png"))
    return written


def viz_training(db: str | Path | Database, train_runs: Sequence[str], out: str | Path, *,
                 x: str = "auto") -> Path:
    """`fmae viz training`: loss and validation curves of the training runs `train_runs`
    (train_runs.name) at `out`: training and validation loss (pre-training's and forecasting's on their
    own axes), validation minFDE6/minADE6 and MR6 for forecasting runs (AvgMinFDE6/AvgMinADE6 and
    ActorMR6 for multi-agent ones, on axes of their own), a star at the best epoch, and the learning rate.

    `x`: "epoch" (1-based), "samples" (training scenarios seen) or "time" (wall seconds), a fine-tuning
    starting where the pre-training its --init came from ended; "auto": samples when such a pre-training
    is recorded, else epoch. Each run in its colour of `fmae_eval.viz.colors` (that of the prediction run
    made from it). Returns `out`; raises FmaeError for an unknown training run or `x`, or an `out` that is
    not .png / .svg or is the database."""
    from fmae_eval.viz.charts import TRAINING_X_AXES, training_figure
    from fmae_eval.viz.colors import run_colors
    from fmae_eval.viz.data import training_history
    from fmae_eval.viz.output import save_figure

    if x != "auto" and x not in TRAINING_X_AXES:
        raise FmaeError(f"--x {x}: choose auto, {', '.join(TRAINING_X_AXES)}")
    out = Path(out)
    database = _figure_database(db, out)
    with database.reader() as con:
        histories = training_history(con, list(train_runs))
        colors = run_colors(con, (), list(train_runs)).training
    return save_figure(training_figure(histories, colors, x), out)


def viz_reliability(db: str | Path | Database, runs: Sequence[str], out: str | Path, *, task: str = SINGLE_AGENT,
                    right: str = "best", miss_threshold: float | None = None, split: str | None = None,
                    cities: Sequence[str] = (), where: str | None = None, common: bool = True,
                    on_note: Callable[[str], None] | None = None) -> Path:
    """`fmae viz reliability`: the reliability diagram of `runs`' mode probabilities (multi-agent: joint
    worlds') at `out`, one colour per run, a mode right when it is the best mode (`right` "best") or its FDE
    is within `miss_threshold` metres ("hit"; default AV2's 2 m): the bins behind `fmae metrics --metrics
    calibration`'s ECE, over the same scenarios as `metrics` (`split`, `cities`, `where`, `common`; `on_note`
    is told what is said of them). Returns `out`.

    Raises FmaeError for unknown runs or runs of another task, runs without a scored scenario, an unknown
    `right`, or an `out` that is not .png / .svg or is the database."""
    from fmae_eval.constants import AV2_MISS_THRESHOLD_M
    from fmae_eval.metrics import check_runs, comparison_scenarios, compute_reliability
    from fmae_eval.viz.charts import reliability_chart, reliability_words
    from fmae_eval.viz.colors import run_colors
    from fmae_eval.viz.output import save_figure

    out = Path(out)
    database = _figure_database(db, out)
    threshold = AV2_MISS_THRESHOLD_M if miss_threshold is None else miss_threshold
    names = list(runs)
    with database.reader() as con:
        check_runs(con, names, task)
        ids, scenarios = comparison_scenarios(con, names, task, selection(split, cities, where), common=common,
                                              database=str(database))
        table = compute_reliability(con, names, task, right=right, miss_threshold_m=threshold, scenarios=ids)
        colors = run_colors(con, names).runs
    if table.num_rows == 0:
        raise FmaeError(f"no scored scenario in run(s) {', '.join(names)} (none has ground truth)")
    for line in scenarios.notes():
        if on_note is not None:
            on_note(line)
    words = reliability_words(right, threshold)
    note = "" if scenarios.comparable else "each run on its own scenarios: not comparable"
    return save_figure(reliability_chart(table, names, colors, right=words, note=note), out)
