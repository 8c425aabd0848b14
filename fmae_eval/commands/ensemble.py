"""`fmae ensemble`: the forecasts of several stored runs merged into one run of at most 6 modes."""

from __future__ import annotations

import enum
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import DbOption
from fmae_eval.constants import AV2_MISS_THRESHOLD_M

# fmae_eval.ensemble.combine's METHODS and defaults, spelled out so the CLI need not import numpy to show
# them (a test keeps the two equal)
DEFAULT_RADIUS_M = AV2_MISS_THRESHOLD_M
DEFAULT_ITERATIONS = 10


class Method(str, enum.Enum):
    """`--method`: how the pooled modes are merged (k-means on endpoints, or non-maximum suppression)."""

    kmeans = "kmeans"
    nms = "nms"


def ensemble(
    db: DbOption,
    runs: Annotated[list[str], typer.Option("--run", help="A member run, once per run (the project's own, cv, "
                                            "or imported submissions; one run alone gives that run back).", show_default=False)],
    out_run: Annotated[str, typer.Option("--out-run", help="Name of the ensemble run to write.", show_default=False)],
    method: Annotated[Method, typer.Option(help="kmeans: probability-weighted k-means of the modes' endpoints, "
                                           "seeded greedily by probability mass; nms: non-maximum suppression on "
                                           "the endpoints. README \"Ensembles of runs\".")] = Method.kmeans,
    modes: Annotated[int, typer.Option(help="Modes of the ensemble (at most 6); each member needs at least "
                                       "this many.", min=1, max=6)] = 6,
    weight: Annotated[Optional[list[float]], typer.Option(
        "--weight", help="A member's weight, once per --run in the same order (default: equal). A run's share of "
        "a scenario's probability is its weight over the weights' sum.", show_default=False)] = None,
    radius: Annotated[float, typer.Option("--radius", help="Metres: endpoints this close count as one answer "
                                          "(kmeans seeding, nms suppression); default the 2 m miss threshold.")
                      ] = DEFAULT_RADIUS_M,
    iterations: Annotated[int, typer.Option(help="kmeans: Lloyd iterations after the seeding.", min=0)
                          ] = DEFAULT_ITERATIONS,
    intersect: Annotated[bool, typer.Option("--intersect", help="Ensemble only the scenarios every member "
                                            "covers (default: refuse runs that cover different scenarios).")
                         ] = False,
    replace: Annotated[bool, typer.Option("--replace", help="Replace an existing run named --out-run.")] = False,
) -> None:
    """Merge the forecasts of several runs into one ordinary run (kind 'ensemble'), scored like any other.

    For each scenario the modes of every member are pooled, each weighted by its run's weight
    times its probability within that run, and merged into at most --modes modes whose
    probabilities sum to 1: each output mode is the trajectory of its cluster's best-weighted
    member, with the cluster's summed probability. All scenarios are merged at once (vectorised).
    The members, method and parameters are recorded in the run's model_config; then
    `fmae metrics --run OUT --run A ...` compares them.
    """
    from fmae_eval import api

    with user_errors(interrupted="the ensemble run was not written; an existing run of that name is unchanged"):
        result = api.ensemble(db, runs, out_run, method=method.value, modes=modes, weights=weight,
                              radius_m=radius, iterations=iterations, intersect=intersect, replace=replace)
    console.print(f"run [bold]{escape(out_run)}[/]: {result.write.scenarios} scenarios, ensemble of "
                  f"{len(runs)} runs ({escape(', '.join(runs))}) by {method.value}, at most {modes} modes")
    if result.left_out:
        err_console.print(f"note: {result.left_out} scenario(s) not covered by every run were left out (--intersect)",
                          markup=False, highlight=False, soft_wrap=True)
    timing = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in result.seconds.items())
    err_console.print(f"took {timing}", markup=False, highlight=False)
