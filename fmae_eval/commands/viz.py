"""`fmae viz scenario|reconstruct|metrics|worst|training`: figures, PNG or SVG by the --out suffix.

Each command reads through one read-only connection, draws after closing it, writes its file
atomically and prints the path of every file it wrote on stdout.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.metrics import Slice
from fmae_eval.commands.options import DbOption
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import (
    DEFAULT_CITY_GROUPS,
    METRIC_COLUMNS,
    check_runs,
    compute_metrics,
    parse_city_group,
)
from fmae_eval.progress import rate_progress

app = typer.Typer(
    help="Figures of scenarios, forecasts, metrics and training (matplotlib; PNG or SVG by the --out suffix).",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)

FigureOut = Annotated[Path, typer.Option("--out", help="The figure to write: FILE.png or FILE.svg.", dir_okay=False)]
ScenarioOption = Annotated[str, typer.Option("--scenario", help="Scenario id, as in `fmae sql \"select scenario_id "
                                             "from scenarios\"` or the report's gallery.")]

# --by of `viz worst`: a per-scenario metric of the scenario_metrics view (all: lower is better)
RankMetric = enum.Enum("RankMetric", {name: name for name in METRIC_COLUMNS}, type=str)


def _wrote(*paths: Path) -> None:
    for path in paths:
        console.print(escape(str(path)), highlight=False)


def _prepare(db: Path, out: Path) -> Database:
    """The database (which must exist) and a check that `out` is a figure file that is not the database."""
    from fmae_eval.viz.output import figure_format

    database = Database(db).require()
    database.refuse_as_output(out)
    figure_format(out)
    return database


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
    """
    from fmae_eval.viz.data import check_scenario_runs, load_scene
    from fmae_eval.viz.output import save_figure
    from fmae_eval.viz.scenes import scenario_figure

    with user_errors():
        database = _prepare(db, out)
        with database.reader() as con:
            if not run:
                run = [r[0] for r in con.execute(
                    "select p.run from predictions p join runs r using (run) where p.scenario_id = ? "
                    "group by p.run, r.created_at order by r.created_at, p.run", [scenario_id]).fetchall()]
            without = check_scenario_runs(con, scenario_id, run)
            scene = load_scene(con, scenario_id, run)
        if without:
            err_console.print(f"note: no forecast of {escape(', '.join(without))} for scenario "
                              f"{escape(scenario_id)}; drawn without it", highlight=False)
        _wrote(save_figure(scenario_figure(scene, run), out))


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
    from fmae_eval.features import extract_features
    from fmae_eval.models.checkpoint import load_model
    from fmae_eval.viz.output import save_figure
    from fmae_eval.viz.reconstruct import reconstruct as run_model
    from fmae_eval.viz.reconstruct import reconstruction_figure

    with user_errors():
        database = _prepare(db, out)
        database.refuse_as_output(out, inputs=(checkpoint,))
        model, info = load_model(checkpoint)
        if info.model_kind != "pretrain":
            raise FmaeError(f"{checkpoint}: a {info.model_kind} checkpoint has no decoder to reconstruct with; give "
                            "a pre-training checkpoint (`fmae train pretrain` writes runs/NAME/best.ckpt)")
        with database.reader() as con:
            if not con.execute("select count(*) from scenarios where scenario_id = ?", [scenario_id]).fetchall()[0][0]:
                raise FmaeError(f"no scenario {scenario_id} in the database")
            sample = extract_features(con, [scenario_id])[0]
        result = run_model(model, sample, seed)
        _wrote(save_figure(reconstruction_figure(result, checkpoint.name), out))


@app.command("metrics")
def metrics(
    db: DbOption,
    run: Annotated[list[str], typer.Option("--run", help="Run to chart; repeat to compare runs (one colour each).")],
    out: FigureOut,
    split: Annotated[Slice, typer.Option("--split", "--by", help="Slice to group the bars by (as `fmae metrics "
                                         "--split`).")] = Slice.city,
    city_group: Annotated[list[str], typer.Option("--city-group", help="City group for --split city_group, "
                                                  "NAME=city,city (repeatable); default: the paper's two.")] = [],
) -> None:
    """Grouped bars of minADE6, minFDE6 and MR6 per slice value, one colour per run, with each
    value's scenario count under it: the numbers of `fmae metrics --split ...`."""
    from fmae_eval.viz.charts import metrics_chart
    from fmae_eval.viz.output import save_figure

    with user_errors():
        groups = tuple(parse_city_group(g) for g in city_group) or DEFAULT_CITY_GROUPS
        database = _prepare(db, out)
        with database.reader() as con:
            check_runs(con, run)
            result = compute_metrics(con, run, split.value, groups)
        if result.num_rows == 0:
            raise FmaeError(f"no scored scenario in run(s) {', '.join(run)} (none has ground truth)")
        _wrote(save_figure(metrics_chart(result, split.value, run), out))


@app.command("worst")
def worst(
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="The run whose worst scenarios to show.")],
    out: Annotated[Path, typer.Option("--out", help="FILE.png or FILE.svg: one contact sheet; any other path: a "
                                      "folder with the sheet (worst.png) and one figure per scenario.")],
    n: Annotated[int, typer.Option("-n", "--num", help="How many scenarios.", min=1, max=200)] = 12,
    by: Annotated[RankMetric, typer.Option("--by", help="Worst by this per-scenario metric (highest first).")
                  ] = RankMetric["minFDE6"],
) -> None:
    """A contact sheet of the run's n worst scenarios, so you see where the model fails; each
    panel is captioned with its rank, scenario id (for `fmae viz scenario`), city and the metric."""
    from fmae_eval.features.fetch import storage_ranges
    from fmae_eval.viz.data import load_scene, worst_scenarios
    from fmae_eval.viz.output import FIGURE_FORMATS, save_figure
    from fmae_eval.viz.scenes import contact_sheet, scenario_figure

    metric = by.value
    with user_errors():
        sheet = out.suffix.lower() in FIGURE_FORMATS
        database = Database(db).require()
        database.refuse_as_output(out)
        if not sheet and out.exists() and not out.is_dir():
            raise FmaeError(f"--out {out}: exists and is not a folder; give FILE.png, FILE.svg or a folder")
        with database.reader() as con:
            chosen = worst_scenarios(con, run, metric, n).to_pylist()
            if not chosen:
                raise FmaeError(f"run {run} has no scored scenario (none has ground truth)")
            ranges = storage_ranges(con)
            with rate_progress("scenarios", err_console) as progress:
                task = progress.add_task("read scenes", total=len(chosen))
                scenes = []
                for row in chosen:
                    scenes.append(load_scene(con, row["scenario_id"], [run], ranges))
                    progress.advance(task)
        captions = [f"#{i + 1} {r['scenario_id']}\n{r['city']} · {metric} {r['value']:.2f}"
                    for i, r in enumerate(chosen)]
        figure = contact_sheet(scenes, captions, f"the {len(scenes)} worst scenarios of run {run} by {metric}", [run])
        if sheet:
            _wrote(save_figure(figure, out))
            return
        out.mkdir(parents=True, exist_ok=True)
        written = [save_figure(figure, out / "worst.png")]
        for i, scene in enumerate(scenes):
            written.append(save_figure(scenario_figure(scene, [run]), out / f"{i + 1:02d}-{scene.scenario_id}.png"))
        _wrote(*written)


@app.command("training")
def training(
    db: DbOption,
    train_run: Annotated[list[str], typer.Option("--train-run", help="Training run (train_runs.name; repeatable).")],
    out: FigureOut,
) -> None:
    """Loss and validation curves per epoch from train_runs / train_epochs: training and validation
    loss, validation minFDE6/minADE6 and MR6 for forecasting runs, and the learning rate."""
    from fmae_eval.viz.charts import training_figure
    from fmae_eval.viz.data import training_history
    from fmae_eval.viz.output import save_figure

    with user_errors():
        database = _prepare(db, out)
        with database.reader() as con:
            histories = training_history(con, train_run)
        _wrote(save_figure(training_figure(histories), out))

