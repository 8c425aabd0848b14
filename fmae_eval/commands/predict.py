"""`fmae predict`: forecasts for the selected scenarios, written as one named run."""

from __future__ import annotations

import enum
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import (
    Bf16Option,
    CitiesOption,
    DbOption,
    Device,
    RayAddressOption,
    RayCpusOption,
    SplitOption,
    Task,
    WhereOption,
    selection,
)
from fmae_eval.errors import FmaeError


@contextmanager
def _quiet_errors() -> Iterator[None]:
    """A torchrun rank other than 0: the same exit code as rank 0, which prints the message."""
    try:
        yield
    except FmaeError as exc:
        raise typer.Exit(exc.exit_code) from None


class ModelKind(str, enum.Enum):
    """`--model`: a checkpoint, or the constant-velocity baseline (cv)."""
    checkpoint = "checkpoint"
    cv = "cv"


def predict(
    db: DbOption,
    run: Annotated[str, typer.Option("--run", help="Name of the run; an existing run of that name is replaced.")],
    checkpoint: Annotated[
        Optional[Path],
        typer.Option(help="Model checkpoint: fmae's own, the paper's Lightning checkpoint, or a bare state dict.",
                     exists=True, dir_okay=False),
    ] = None,
    model: Annotated[ModelKind, typer.Option(help="'cv' runs the constant-velocity baseline (no checkpoint).")] = ModelKind.checkpoint,
    split: SplitOption = None,
    cities: CitiesOption = None,
    where: WhereOption = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.", min=1)] = 32,
    lock_wait: Annotated[float, typer.Option("--lock-wait", help="Seconds to wait, at each open, while another "
                                             "process holds the database.", min=0.0)] = 60.0,
    task: Annotated[Optional[Task], typer.Option(
        "--task", help="single-agent (the focal track) or multi-agent (every scored track jointly, one probability "
        "per joint mode); default: what the checkpoint was trained for (given, it must match it), single-agent for "
        "--model cv.")] = None,
    device: Annotated[Device, typer.Option("--device", help="Where the checkpoint's model runs: cpu (default), cuda, "
                                           "or auto (the GPU when there is one, else the CPU).")] = Device.cpu,
    bf16: Bf16Option = False,
    engine: Annotated[str, typer.Option(help="Where the forecasts are made: local (this process) or ray (Ray actors, "
                                        "each holding the model once; needs the ray extra, see docs/cluster.md); the "
                                        "features are read and the run written here either way.")] = "local",
    ray_address: RayAddressOption = None,
    ray_cpus: RayCpusOption = 0,
    num_actors: Annotated[int, typer.Option(help="With --engine ray: how many actors forecast; 0 = one per cluster CPU "
                                            "(or per GPU share with --num-gpus-per-actor).", min=0)] = 0,
    num_gpus_per_actor: Annotated[float, typer.Option(help="With --engine ray: each actor's share of a GPU (1, 0.5); "
                                                      "0 = the actors run on CPUs.", min=0.0)] = 0.0,
) -> None:
    """Forecast the focal track of the selected scenarios and store the run in the database.

    A multi-agent checkpoint (`fmae train ... --task multi-agent`) forecasts every scored track
    (object category 2 and 3) jointly instead: one row per scenario, scored track and joint mode
    in joint_predictions, each with its joint mode's probability; scenarios without a scored track
    are left out and recorded like other rejections.

    Forecasts are stored in the world (city) frame, 6 modes x 60 steps with probabilities
    (one mode with probability 1 for the constant-velocity baseline). The run is written in one
    transaction: an interrupted predict leaves the previous run of that name (if any) intact and
    no partial rows. Scenarios with non-finite forecasts are left out, named on stderr and
    recorded in ingest_errors (stage predict); the exit code is then 1.

    The database is read in short read-only spans and written only by that final transaction,
    so other processes can write it meanwhile; forecasts are staged in a folder beside the
    database until then. Under `torchrun --nproc_per_node N -m fmae_eval predict ...` the
    selection is split over the processes and rank 0 writes the run. With `--engine ray` the
    forecasts are made by Ray actors instead (docs/cluster.md); the run is written here the same way.
    """
    from fmae_eval import api

    main = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 reports
    interrupted = "the run was not written (a run is written whole or not at all); an existing run of that name is unchanged"
    with user_errors(interrupted=interrupted) if main else _quiet_errors():
        chosen = selection(split, cities, where)
        if model is ModelKind.cv and checkpoint is not None:
            raise FmaeError("--model cv takes no --checkpoint")
        if model is ModelKind.checkpoint and checkpoint is None:
            raise FmaeError("give --checkpoint CKPT, or --model cv for the constant-velocity baseline")
        written = api.predict(db, run, checkpoint=checkpoint, cv=model is ModelKind.cv, split=chosen.split,
                              cities=chosen.cities, where=chosen.where, batch_size=batch_size, lock_wait_s=lock_wait,
                              console=err_console, task=None if task is None else task.value,
                              device=device.torch_device(), bf16=bf16, engine=engine, ray_address=ray_address,
                              ray_cpus=ray_cpus, num_actors=num_actors, num_gpus_per_actor=num_gpus_per_actor)
    if not main:
        return
    console.print(f"run [bold]{escape(run)}[/]: {written.scenarios} scenarios forecast ({escape(chosen.describe())}) "
                  f"-> {escape(str(db))}")
    if written.rejected:
        err_console.print(written.rejection_note(run), markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1)
