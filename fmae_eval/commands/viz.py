"""`fmae viz scenario|animate|reconstruct|metrics|reliability|worst|training`: figures, PNG or SVG by the --out
suffix (the animation GIF or MP4).

Each command reads through one read-only connection, draws after closing it, writes its file
atomically and prints the path of every file it wrote on stdout.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.metrics import SLICE_METAVAR, parse_slice
from fmae_eval.commands.options import (
    DEFAULT_TASK,
    CitiesOption,
    DataSplitOption,
    DbOption,
    HorizonsOption,
    KOption,
    MetricFamiliesOption,
    MissThresholdOption,
    OwnScenariosOption,
    TaskOption,
    WhereOption,
    metric_choice,
    selection,
)
from fmae_eval.progress import rate_progress
from fmae_eval.tasks import TASKS
from fmae_eval.vocabulary import metric_names

app = typer.Typer(
    help="Figures of scenarios, forecasts, metrics and training (matplotlib; PNG or SVG by the --out suffix).",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)

FigureOut = Annotated[Path, typer.Option("--out", help="The figure to write: FILE.png or FILE.svg.", dir_okay=False)]
ScenarioOption = Annotated[str, typer.Option("--scenario", help="Scenario id, as in `fmae sql \"select scenario_id "
                                             "from scenarios\"` or the report's gallery.")]

# --by of `viz worst`: a metric of any task, on each scenario alone (all: lower is better); it must be one of
# the run's task, which the runs table records
RankMetric = enum.Enum("RankMetric", {name: name for task in TASKS for name in metric_names(task)}, type=str)


class TrainingX(str, enum.Enum):
    """What `viz training --x` plots against."""

    auto = "auto"
    epoch = "epoch"
    samples = "samples"
    time = "time"


def _wrote(*paths: Path) -> None:
    for path in paths:
        console.print(escape(str(path)), highlight=False)


@app.command("scenario")
def scenario(
    db: DbOption,
    scenario_id: ScenarioOption,
    out: FigureOut,
    run: Annotated[list[str], typer.Option("--run", help="Run whose forecast to draw (repeatable); default: every "
                                           "run with a forecast for this scenario, oldest first.")] = [],
) -> None:
    """Draw one scenario: lanes, every agent's history, the focal track with its ground-truth
    future, and each run's modes (width and opacity by probability, the most probable mode thickest).

    The legend gives each run's minFDE6 and minADE6 on this scenario; the axes have one scale
    (a metres scale bar) and the title names the scenario, its city, source and split.

    Multi-agent runs (no --task needed: the run's own) get a panel each: every scored track with its
    ground truth, each joint world across them in its own colour, its probability in the legend, the
    best world (lowest average FDE) thickest; the panel's title gives AvgMinFDE6 and AvgMinADE6.
    """
    from fmae_eval import api

    with user_errors():
        figure = api.viz_scenario(db, scenario_id, out, runs=run)
        if figure.without:
            err_console.print(f"note: no forecast of {escape(', '.join(figure.without))} for scenario "
                              f"{escape(scenario_id)}; drawn without it", highlight=False)
        _wrote(figure.out)


@app.command("animate")
def animate(
    db: DbOption,
    scenario_id: ScenarioOption,
    out: Annotated[Path, typer.Option("--out", help="The animation to write: FILE.gif, or FILE.mp4 where ffmpeg "
                                      "is installed.", dir_okay=False)],
    run: Annotated[list[str], typer.Option("--run", help="Run whose forecast to draw (repeatable); default: every "
                                           "run with a forecast for this scenario, oldest first.")] = [],
    fps: Annotated[int, typer.Option("--fps", help="Frames per second (10: the scenario's own 10 Hz, in real "
                                     "time with --stride 1).")] = 10,
    stride: Annotated[int, typer.Option("--stride", help="One frame every this many timesteps (2: half the "
                                        "frames, a smaller file).", min=1)] = 1,
) -> None:
    """Play one scenario: every agent through its 5 s of history, then the 6 s of future with the
    ground truth and each run's modes growing step by step (as av2's visualize_scenario plays one).
    A multi-agent run is played in a panel of its own: each joint world, in a colour of its own,
    grows across every scored track under their ground truth, the best world marked.

    The same colours, window and styles as `fmae viz scenario`; the last frame is held a moment
    before the GIF loops.
    """
    from fmae_eval import api

    progress = rate_progress("frames", err_console)  # shown while the frames are drawn
    tasks = []

    def start(total: int) -> None:
        progress.start()
        tasks.append(progress.add_task("draw frames", total=total))

    with user_errors():
        try:
            animation = api.viz_animate(db, scenario_id, out, runs=run, fps=fps, stride=stride, on_start=start,
                                        on_progress=lambda n: progress.advance(tasks[0], n))
        finally:
            progress.stop()
        if animation.without:
            err_console.print(f"note: no forecast of {escape(', '.join(animation.without))} for scenario "
                              f"{escape(scenario_id)}; drawn without it", highlight=False)
        err_console.print(f"{animation.frames} frames", highlight=False)
        _wrote(animation.out)


@app.command("reconstruct")
def reconstruct(
    db: DbOption,
    checkpoint: Annotated[Path, typer.Option(help="A pre-training checkpoint (`fmae train pretrain` writes "
                                             "runs/NAME/best.ckpt; the paper's MAE Lightning file works too).",
                                             exists=True, dir_okay=False)],
    scenario_id: ScenarioOption,
    out: FigureOut,
    seed: Annotated[int, typer.Option(help="Seed of the random mask (the model's own mask ratios).")] = 0,
) -> None:
    """The paper's Figure 1 for one scenario: the original scene, the masked input the encoder sees
    (hidden histories, futures and lanes faint), and the masked autoencoder's reconstruction.

    Drawn in the scenario's local frame (the focal track at the origin, heading along +x); the
    features are computed from the database as `fmae predict` does.
    """
    from fmae_eval import api

    with user_errors():
        _wrote(api.viz_reconstruct(db, checkpoint, scenario_id, out, seed=seed))


@app.command("metrics")
def metrics(
    db: DbOption,
    run: Annotated[list[str], typer.Option("--run", help="Run to chart; repeat to compare runs (one colour each).")],
    out: FigureOut,
    split: Annotated[str, typer.Option("--split", "--by", metavar=SLICE_METAVAR, help="Slice to group the bars by, or "
                                       "two comma-separated (e.g. source,city), as `fmae metrics --split` (the slice, "
                                       "not the data split: that is --data-split).")] = "city",
    city_group: Annotated[list[str], typer.Option("--city-group", help="City group for --split city_group, "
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
    """Grouped bars of minADE6, minFDE6 and MR6 per slice value, one colour per run, with each
    value's scenario count under it: the numbers of `fmae metrics --split ...`, over the same
    scenarios (several runs: those they all scored, unless --own-scenarios). Multi-agent runs
    (their own task, no --task needed): AvgMinADE6, AvgMinFDE6 and ActorMR6.

    --metrics FAMILIES (with --k, --horizons, --miss-threshold, as `fmae metrics` takes them): a panel per
    metric of the chosen families (with leaderboard: the three above first), whiskers where the metric has a
    bootstrap interval (ECE and mAP have none)."""
    from fmae_eval import api

    slice_name = parse_slice(split)
    chosen = selection(data_split, cities, where)
    family_names, k_values, horizons_s = metric_choice(families, ks, horizons)
    with user_errors():
        _wrote(api.viz_metrics(db, run, out, by=slice_name, city_groups=city_group or None, split=chosen.split,
                               cities=chosen.cities, where=chosen.where, common=not own_scenarios,
                               families=family_names, k=k_values, horizons=horizons_s, miss_threshold=miss_threshold,
                               on_note=lambda line: err_console.print(line, highlight=False, markup=False)))


class Right(str, enum.Enum):
    """What makes a mode right in `viz reliability` (fmae_eval/metrics.py RELIABILITY_RIGHT)."""

    best = "best"
    hit = "hit"


@app.command("reliability")
def reliability(
    db: DbOption,
    run: Annotated[list[str], typer.Option("--run", help="Run to draw; repeat to compare runs (one colour each).")],
    out: FigureOut,
    task: TaskOption = DEFAULT_TASK,
    right: Annotated[Right, typer.Option("--right", help="best: a mode is right when it is the best mode (lowest "
                                         "FDE, ties to the first); hit: when its FDE is within --miss-threshold.")]
    = Right.best,
    miss_threshold: Annotated[Optional[float], typer.Option("--miss-threshold", metavar="M", help="Metres, for "
                                                            "--right hit (default AV2's 2.0).")] = None,
    data_split: DataSplitOption = None,
    cities: CitiesOption = None,
    where: WhereOption = None,
    own_scenarios: OwnScenariosOption = False,
) -> None:
    """Reliability diagram of the mode probabilities (multi-agent: joint worlds'): the share right against
    the mean probability in 10 equal-width bins, one colour per run with its ECE, and the share of modes per
    bin: the bins of `fmae metrics --metrics calibration`, over the same scenarios."""
    from fmae_eval import api

    chosen = selection(data_split, cities, where)
    with user_errors():
        _wrote(api.viz_reliability(db, run, out, task=task.value, right=right.value, miss_threshold=miss_threshold,
                                   split=chosen.split, cities=chosen.cities, where=chosen.where,
                                   common=not own_scenarios,
                                   on_note=lambda line: err_console.print(line, highlight=False, markup=False)))


@app.command("worst")
def worst(
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="The run whose worst scenarios to show.")],
    out: Annotated[Path, typer.Option("--out", help="FILE.png or FILE.svg: one contact sheet; any other path: a "
                                      "folder with the sheet (worst.png) and one figure per scenario.")],
    n: Annotated[int, typer.Option("-n", "--num", help="How many scenarios.", min=1, max=200)] = 12,
    by: Annotated[RankMetric | None, typer.Option("--by", help="Worst by this metric of the run's task on each "
                                                  "scenario (highest first); default: minFDE6, AvgMinFDE6 for a "
                                                  "multi-agent run.", show_default=False)] = None,
    data_split: DataSplitOption = None,
    cities: CitiesOption = None,
    where: WhereOption = None,
) -> None:
    """A contact sheet of the run's n worst scenarios, so you see where the model fails; each
    panel is captioned with its rank, scenario id (for `fmae viz scenario`), city and the metric.
    A multi-agent run's panels show every scored track and its joint worlds, one colour each."""
    from fmae_eval import api

    progress = rate_progress("scenarios", err_console)  # shown while the scenes are read
    tasks = []

    def start(total: int) -> None:
        progress.start()
        tasks.append(progress.add_task("read scenes", total=total))

    def advance(n: int) -> None:
        progress.advance(tasks[0], n)
        if progress.tasks[0].finished:
            progress.stop()

    with user_errors():
        try:
            chosen = selection(data_split, cities, where)
            written = api.viz_worst(db, run, out, n=n, by=None if by is None else by.value, split=chosen.split, cities=chosen.cities,
                                    where=chosen.where, on_start=start, on_progress=advance)
        finally:
            progress.stop()
        _wrote(*written)


@app.command("training")
def training(
    db: DbOption,
    train_run: Annotated[list[str], typer.Option("--train-run", help="Training run (train_runs.name; repeatable).")],
    out: FigureOut,
    x: Annotated[TrainingX, typer.Option("--x", help="Plot against the 1-based epoch, the training scenarios seen "
                                         "or the wall time; a fine-tuning then starts where the pre-training of "
                                         "its --init ended. auto: samples when that pre-training is recorded, "
                                         "else epoch.")] = TrainingX.auto,
) -> None:
    """Loss and validation curves from train_runs / train_epochs: training and validation loss
    (pre-training's and forecasting's on their own axes), validation minFDE6/minADE6 and MR6 for
    forecasting runs (AvgMinFDE6/AvgMinADE6 and ActorMR6 for multi-agent ones), a star at the best
    epoch, and the learning rate; each run in the colour of the prediction run made from it."""
    from fmae_eval import api

    with user_errors():
        _wrote(api.viz_training(db, train_run, out, x=x.value))


@app.command("ablation")
def ablation(
    db: DbOption,
    experiment: Annotated[str, typer.Option("--experiment", help="The paper-ablations experiment: its --name, else "
                                            "its --out folder's name.")],
    out: FigureOut,
) -> None:
    """The paper's mask-ratio figure from `fmae experiment paper-ablations --table mask-ratio`: minADE,
    minFDE and MR against the ratio, a curve for the history ratio (lane ratio 0.5) and one for the
    lane ratio (history ratio 0.5), each point the mean over the seeds with its 95 % t-interval, the
    model trained from scratch as a dashed line. Measured values only: the paper publishes no numbers
    for this figure."""
    from fmae_eval import api

    with user_errors():
        _wrote(api.viz_ablation(db, experiment, out))
