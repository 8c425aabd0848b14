"""`fmae features`: compute the Forecast-MAE model inputs from the raw tables and cache them."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.commands.options import (
    DEFAULT_TASK,
    DbOption,
    RayAddressOption,
    RayCpusOption,
    SplitOption,
    TaskOption,
)
from fmae_eval.progress import rate_progress
from fmae_eval.stopping import EXIT_BY_SIGNAL_BASE, WorkStopped
from fmae_eval.tasks import TASKS

app = typer.Typer(
    help="Model inputs (Forecast-MAE features) computed from the ingested tables and cached in the database.",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)

EXIT_SOME_FAILED = 1
SHOWN_FAILURES = 5


@app.command("build")
def build(
    db: DbOption,
    split: SplitOption = None,
    rebuild: Annotated[bool, typer.Option("--rebuild", help="Recompute scenarios whose cached features are "
                                          "already current too.")] = False,
    batch_size: Annotated[int, typer.Option(help="Scenarios per SQL fetch and per write transaction.", min=1)] = 256,
    task: TaskOption = DEFAULT_TASK,
    engine: Annotated[str, typer.Option(help="Where the features are computed: local (this process) or ray (Ray "
                                        "tasks, a batch each; needs the ray extra, see docs/cluster.md); the raw rows "
                                        "are read and the features written here either way.")] = "local",
    ray_address: RayAddressOption = None,
    ray_cpus: RayCpusOption = 0,
) -> None:
    """Compute and cache the model inputs of every ingested scenario (or of one split).

    `--task multi-agent` builds the multi-agent task's features instead (scene around the AV,
    every scored track kept; README "Multi-agent features"), cached apart in
    scenario_features_multiagent.

    Features come from the scenarios, object_states and lane_segments tables only, following
    the paper's conventions (150 m scene around the focal track at the current step, local
    frame, padded steps and lane points). They land in the scenario_features table, one row
    per scenario, each whole or not at all. Scenarios whose features are current (same
    extractor version, not re-ingested since) are skipped, so rerunning after an interruption
    or an upgrade only does what is left.

    A scenario that cannot be featurised (e.g. its focal track has no state at the current
    step) does not stop the run: it is listed below and recorded in the feature_errors table.

    With `--engine ray` the features of each batch are computed by a Ray task (docs/cluster.md);
    they are read and written here, the same rows as a local build.

    Needs the database to itself (DuckDB allows one writer): stop trainings or predictions
    reading it first. Ctrl-C (or SIGTERM) stops after the batch being written, which is kept.
    Exit codes: 0 all built or current; 1 some scenarios failed; 2 bad input; 130 interrupted
    (Ctrl-C); 143 stopped by SIGTERM.
    """
    try:
        summary = _build(db, split, rebuild, batch_size, task.value, (engine, ray_address, ray_cpus))
    except WorkStopped as stopped:  # the build's FeatureBuildStopped
        fail(escape(str(stopped)), stopped.exit_code)
    except KeyboardInterrupt:  # before the build itself began
        fail("interrupted (Ctrl-C) before any features were written", EXIT_BY_SIGNAL_BASE + signal.SIGINT)
    _print_build_summary(db, summary)


def _build(db: Path, split: Optional[str], rebuild: bool, batch_size: int, task: str,
           where: tuple[str, Optional[str], int] = ("local", None, 0)):
    from fmae_eval import api

    progress = rate_progress("scenarios", err_console)  # shown once the scenarios are counted
    bars = []

    def start(total: int) -> None:
        progress.start()
        bars.append(progress.add_task("features", total=total))

    with user_errors():
        try:
            return api.build_features(db, split=split, rebuild=rebuild, batch_size=batch_size, task=task,
                                      on_start=start, on_progress=lambda n: progress.advance(bars[0], n),
                                      engine=where[0], ray_address=where[1], ray_cpus=where[2])
        finally:
            progress.stop()


def _print_build_summary(db: Path, summary) -> None:
    parts = [f"[green]{summary.built} built[/]"]
    if summary.skipped_current:
        parts.append(f"{summary.skipped_current} already current (use --rebuild to recompute)")
    if summary.failed:
        parts.append(f"[red]{summary.failed} failed[/]")
    console.print(" · ".join(parts))
    for failure in summary.failures[:SHOWN_FAILURES]:
        err_console.print(f"  [red]✗[/] {escape(failure.message())}", highlight=False, soft_wrap=True)
    if summary.failed:
        more = f" ({summary.failed - SHOWN_FAILURES} more)" if summary.failed > SHOWN_FAILURES else ""
        err_console.print(
            f"  all failures{more}: fmae sql \"select * from feature_errors\" --db {escape(str(db))}", highlight=False
        )
        raise typer.Exit(EXIT_SOME_FAILED)


@app.command("status")
def status(db: DbOption, split: SplitOption = None, task: TaskOption = DEFAULT_TASK) -> None:
    """Show how many scenarios have current, stale, missing or failed features (read-only)."""
    from fmae_eval import api

    with user_errors():
        state = api.feature_status(db, split=split, task=task.value)
    spec = TASKS[task.value]
    label = spec.qualified("feature version")
    console.print(
        f"{label} {api.feature_version(task.value)}: {state.scenarios} scenarios · [green]{state.current} current[/] · "
        f"{state.stale} stale · {state.missing} missing · [red]{state.failed} failed[/]"
    )
    if state.stale or state.missing:
        split_arg = f" --split {escape(split)}" if split else ""
        err_console.print(f"run `fmae features build --db {escape(str(db))}{split_arg}{spec.task_flag}` "
                          "to build the rest")
