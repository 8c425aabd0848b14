"""The options several commands share, defined once: the database, the scenario selection, training settings.

Each is an `Annotated` type; a command takes it as `db: DbOption` and gives the default in its
signature, so the help text and the checks stay the same everywhere.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import fail
from fmae_eval.database.selection import ScenarioSelection, parse_cities
from fmae_eval.tasks import SINGLE_AGENT, TASKS
from fmae_eval.vocabulary import METRIC_FAMILIES

WHERE_HELP = (
    "SQL predicate over the scenarios table only (its columns, operators, functions; no subqueries, no ';'), "
    "e.g. \"num_tracks > 20 and city != 'miami'\"."
)

DbOption = Annotated[
    Path,
    typer.Option("--db", help="The fmae DuckDB file (`fmae ingest av2 PATH --db FILE` creates it; any command "
                 "that writes brings its schema up to date).", dir_okay=False),
]

# commands that only read also take a folder written by `fmae export parquet`
ReadDbOption = Annotated[
    Path,
    typer.Option("--db", help="The fmae DuckDB file, or a folder written by `fmae export parquet` (read-only: "
                 "DuckDB views over its Parquet files)."),
]

# --out naming an existing DuckDB database (told by its header) is refused without it
ForceOption = Annotated[bool, typer.Option(
    "--force", help="Overwrite --out even when it is an existing DuckDB database (refused without --force).")]


# The forecasting task of a run (runs.task): one member per entry of fmae_eval/tasks.py TASKS, named
# after it with '_' for '-' (Task.single_agent = "single-agent", Task.multi_agent = "multi-agent");
# TASKS[member.value] is its fmae_eval.tasks.Task.
Task = enum.Enum("Task", {name.replace("-", "_"): name for name in TASKS}, type=str, module=__name__)
Task.__doc__ = "The forecasting task of a run (runs.task; fmae_eval/tasks.py TASKS)."
DEFAULT_TASK = Task(SINGLE_AGENT)  # --task left out


# one --task for predict, metrics, export/import submission
TaskOption = Annotated[Task, typer.Option(
    "--task", help="single-agent: the focal track (Argoverse 2 single-agent task); multi-agent: every scored "
    "track (object category 2 and 3) jointly, one probability per joint mode (Argoverse 2 multi-agent task).")]

# which scenarios a command works on (predict, features)
SplitOption = Annotated[
    Optional[str],
    typer.Option(help="Only scenarios of this split (as ingested: train, val, test, or your --split name); "
                 "default: every split."),
]
CitiesOption = Annotated[Optional[str], typer.Option(help="Only these cities, comma-separated, e.g. "
                                                     "miami,pittsburgh,austin.")]
WhereOption = Annotated[Optional[str], typer.Option(help="Only scenarios where this holds: " + WHERE_HELP)]

# the scenarios a scoring or drawing command scores (metrics, report, viz metrics, viz worst): --split
# and --by are the slice there (the card's `fmae metrics --split city`), so the data split is --data-split
DataSplitOption = Annotated[
    Optional[str],
    typer.Option("--data-split", help="Only scenarios of this data split (as ingested: train, val, test, or your "
                 "--split name; what `fmae predict --split` takes); default: every split."),
]
OwnScenariosOption = Annotated[bool, typer.Option(
    "--own-scenarios", help="Score each run on all of its own scored scenarios. Default: several runs are scored "
    "on the scenarios they all scored (stderr says how many each has and how many were left out); with this "
    "the rows are not comparable and no differences are shown.")]

# the metric families beyond the leaderboard and their parameters (metrics, report, viz metrics): one definition,
# parsed by `metric_choice`; the API's keywords of the same names (families=, k=, horizons=, miss_threshold=) take
# what it returns
FAMILY_HELP = "; ".join(f"{f.name}: {f.help}" for f in METRIC_FAMILIES)
MetricFamiliesOption = Annotated[Optional[str], typer.Option(
    "--metrics", metavar="FAMILY[,FAMILY]", help=f"Metric families to compute, comma-separated: {FAMILY_HELP}. "
    "Left out: the leaderboard alone (with --k/--horizons/--miss-threshold: leaderboard,horizons).")]
KOption = Annotated[Optional[str], typer.Option(
    "--k", metavar="K[,K]", help="K values (1 to 6) of the horizons, brier and drivable families, e.g. 1,3,6 "
    "[default: 1,6].")]
HorizonsOption = Annotated[Optional[str], typer.Option(
    "--horizons", metavar="S[,S]", help="Horizons of the horizons family, seconds of the future (0.1 to 6, in "
    "0.1 s steps), e.g. 1,3,6 [default: 1,3,6].")]
MissThresholdOption = Annotated[Optional[float], typer.Option(
    "--miss-threshold", metavar="M", help="Miss threshold in metres of the horizons family's MR (the "
    "leaderboard's MR1/MR6 stay at AV2's 2.0 m) and the calibration family's ECE_hit [default: 2.0].")]


def _numbers(option: str, value: str | None, kind: type) -> list | None:
    """A comma-separated option's numbers ("1,3,6"), None when not given; exit 2 naming the option otherwise."""
    if value is None:
        return None
    try:
        numbers = [kind(v) for v in value.split(",")]
    except ValueError:
        numbers = []
    if not numbers:
        fail(f"{option} {escape(repr(value))}: give comma-separated numbers, e.g. {option} 1,3,6")
    return numbers


def metric_choice(families: str | None, ks: str | None,
                  horizons: str | None) -> tuple[list[str] | None, list[int] | None, list[float] | None]:
    """--metrics, --k and --horizons as the API's `families`, `k` and `horizons` (None where not given); exit 2
    naming the option for --k or --horizons values that are not numbers (the API checks the rest)."""
    names = None if families is None else [f.strip() for f in families.split(",") if f.strip()]
    return names, _numbers("--k", ks, int), _numbers("--horizons", horizons, float)


# the training and validation scenarios of train and experiment
TrainSplit = Annotated[Optional[str], typer.Option("--split", help="Training scenarios: this split ('' = any).")]
TrainCities = Annotated[Optional[str], typer.Option("--cities", help="Training scenarios: only these cities, "
                                                    "comma-separated, e.g. miami,pittsburgh,austin.")]
TrainWhere = Annotated[Optional[str], typer.Option("--where", help="Training scenarios: " + WHERE_HELP)]
ValSplit = Annotated[Optional[str], typer.Option(help="Validation scenarios: this split ('' = any).")]
ValCities = Annotated[Optional[str], typer.Option(help="Validation scenarios: only these cities, e.g. "
                                                  "dearborn,palo-alto,washington-dc.")]
ValWhere = Annotated[Optional[str], typer.Option(help="Validation scenarios: " + WHERE_HELP)]


def selection(split: str | None, cities: str | None, where: str | None) -> ScenarioSelection:
    """The scenarios chosen by --split/--cities/--where ('' for split or where means: no filter)."""
    return ScenarioSelection(split=split or None, cities=parse_cities(cities), where=where or None)


class ModelSize(str, enum.Enum):
    """The named sizes of fmae_eval/models/sizes.py (`SIZES`; a test keeps the two equal). Spelled out here
    because importing the sizes imports torch, a second the CLI should not spend on every command."""

    paper = "paper"
    small = "small"
    tiny = "tiny"


class Device(str, enum.Enum):
    """`--device`: auto (the GPU when there is one), cpu or cuda."""
    auto = "auto"  # the GPU when there is one, else the CPU
    cpu = "cpu"
    cuda = "cuda"

    def torch_device(self) -> str | None:
        """The device name training takes: None lets it choose (auto)."""
        return None if self is Device.auto else self.value


# training settings shared by train and experiment
SizeOption = Annotated[ModelSize, typer.Option("--size", help="Model size: paper, small (CPU experiments) or "
                                               "tiny (tests).")]
BatchSizeOption = Annotated[int, typer.Option("--batch-size", help="Scenarios per optimiser step, over all "
                                              "processes together.", min=1)]
LrOption = Annotated[float, typer.Option("--lr", help="Peak learning rate (AdamW).", min=0.0)]
DropPathOption = Annotated[float, typer.Option("--drop-path", help="Stochastic depth rate (rises linearly over "
                                               "the blocks).", min=0.0, max=0.99)]
SeedOption = Annotated[int, typer.Option("--seed", help="Random seed (model init, shuffling, drop path, masking).")]
WorkersOption = Annotated[int, typer.Option("--workers", help="DataLoader worker processes per training process.",
                                            min=0)]
Bf16Option = Annotated[bool, typer.Option("--bf16", help="bfloat16 autocast (for GPUs that support it).")]
DeviceOption = Annotated[Device, typer.Option("--device", help="Where to train; auto: the GPU when there is one, "
                                              "else the CPU.")]
BnRealLanesOption = Annotated[bool, typer.Option(
    "--bn-real-lanes-only", help="Training: the lane embedding's BatchNorm statistics over the real lanes only. "
    "Default: the paper's code, whose statistics include the batch's zero-filled padded lane slots (README "
    "\"Where the paper's code departs from its text\"). Recorded in the checkpoints and train_runs.")]
MaeExcludePaddingOption = Annotated[bool, typer.Option(
    "--mae-exclude-padding", help="Pre-training: the encoder ignores the padded slots of the packed visible "
    "tokens. Default: the paper's code, which attends to them with +1 added to their scores (a float "
    "padding mask). Recorded in the checkpoints and train_runs.")]
ReferenceStepOption = Annotated[bool, typer.Option(
    "--reference-step", help="Train and validate with the models' reference computation (the paper code's, "
    "module by module) instead of its exact rewrite, which computes the same losses, gradients and "
    "validation metrics up to float rounding in about half the time or less.")]


# `--engine ray` (docs/cluster.md): the options every command with the Ray engine shares (its own
# `--engine` says what runs there)
RayAddressOption = Annotated[Optional[str], typer.Option(help="With --engine ray: the cluster to join (as `ray start --head` "
                                                         "prints it); default: start a local Ray.")]
RayCpusOption = Annotated[int, typer.Option(help="With --engine ray and no --ray-address: the local Ray's CPUs; 0 = one per core.",
                                            min=0)]
