"""`fmae train pretrain|finetune|scratch`: train Forecast-MAE models on the database's scenarios.

The same command runs alone or as each process of
`torchrun --nproc_per_node N -m fmae_eval train ...` (DistributedDataParallel).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Optional

import typer

from fmae_eval.commands.common import EXIT_USAGE, console, user_errors
from fmae_eval.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.selection import ScenarioSelection, parse_cities

app = typer.Typer(
    help="Train Forecast-MAE: masked-autoencoder pre-training, fine-tuning from it, or forecasting from scratch. "
    "Runs under `torchrun --nproc_per_node N -m fmae_eval train ...` unchanged.",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)

WHERE_HELP = (
    "SQL predicate over the scenarios table only (its columns, operators, functions; no subqueries, no ';'), "
    "e.g. \"num_tracks > 20 and city != 'miami'\"."
)

DbOption = Annotated[
    Path,
    typer.Option("--db", help="The fmae DuckDB file with ingested scenarios whose features are built "
                 "(`fmae ingest av2`, then `fmae features build`); the run's history is written to it.",
                 dir_okay=False),
]
Out = Annotated[Path, typer.Option("--out", help="Run folder to create, e.g. runs/NAME (must not exist; it is "
                                   "built in runs/.NAME.partial and renamed when training finishes).", file_okay=False)]
Name = Annotated[Optional[str], typer.Option(help="Run name in train_runs (default: the --out folder name).")]
Split = Annotated[Optional[str], typer.Option(help="Training scenarios: this split ('' = any).")]
Cities = Annotated[Optional[str], typer.Option(help="Training scenarios: only these cities, comma-separated, "
                                               "e.g. miami,pittsburgh,austin.")]
Where = Annotated[Optional[str], typer.Option(help="Training scenarios: " + WHERE_HELP)]
ValSplit = Annotated[Optional[str], typer.Option(help="Validation scenarios: this split ('' = any).")]
ValCities = Annotated[Optional[str], typer.Option(help="Validation scenarios: only these cities, e.g. "
                                                  "dearborn,palo-alto,washington-dc.")]
ValWhere = Annotated[Optional[str], typer.Option(help="Validation scenarios: " + WHERE_HELP)]
Size = Annotated[str, typer.Option(help="Model size: paper, small (CPU experiments) or tiny (tests).")]
Epochs = Annotated[int, typer.Option(help="Training epochs.", min=1)]
BatchSize = Annotated[int, typer.Option(help="Scenarios per optimiser step, over all processes together.", min=1)]
Lr = Annotated[float, typer.Option(help="Peak learning rate (AdamW).", min=0.0)]
MinLr = Annotated[float, typer.Option(help="Learning rate at the end of the cosine decay.", min=0.0)]
WeightDecay = Annotated[float, typer.Option(help="AdamW weight decay of Linear/Conv/attention weights.", min=0.0)]
Warmup = Annotated[int, typer.Option(help="Epochs of linear learning-rate warm-up.", min=0)]
GradClip = Annotated[float, typer.Option(help="Clip the gradient norm to this.", min=0.0)]
DropPath = Annotated[float, typer.Option(help="Stochastic depth rate (rises linearly over the blocks).", min=0.0,
                                         max=0.99)]
TimeBudget = Annotated[Optional[float], typer.Option("--time-budget-s", help="Stop after the epoch that passes "
                                                     "this many seconds (default: run every epoch).", min=0.0)]
Seed = Annotated[int, typer.Option(help="Random seed (model init, shuffling, drop path, masking).")]
Workers = Annotated[int, typer.Option(help="DataLoader worker processes per training process.", min=0)]
Bf16 = Annotated[bool, typer.Option("--bf16", help="bfloat16 autocast (for GPUs that support it).")]
Device = Annotated[Optional[str], typer.Option(help="cpu or cuda (default: the GPU when there is one, else CPU).")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue the unfinished run of --out from its last "
                                      "epoch, with the same result as an uninterrupted run.")]


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """Rank 0 (or a lone process) prints `error: ...`; the other torchrun ranks exit quietly."""
    if int(os.environ.get("RANK", "0")) == 0:
        with user_errors():
            yield
        return
    try:
        yield
    except FmaeError:
        raise typer.Exit(EXIT_USAGE) from None


def _selection(split: str | None, cities: str | None, where: str | None) -> ScenarioSelection:
    return ScenarioSelection(split=split or None, cities=parse_cities(cities), where=where or None)


def _run(phase: str, model, *, db: Path, out: Path, name, split, cities, where, val_split, val_cities, val_where,
         epochs, batch_size, lr, min_lr, weight_decay, warmup_epochs, grad_clip, drop_path, time_budget_s, seed,
         workers, bf16, device, resume, init: Path | None = None, allow_partial_init: bool = False, size=None) -> None:
    """Build the frozen configs from the options and train; every option arrives by name."""
    from trainers.config import Recipe, TrainConfig
    from trainers.run import train

    try:
        recipe = Recipe(epochs=epochs, batch_size=batch_size, lr=lr, min_lr=min_lr, weight_decay=weight_decay,
                        warmup_epochs=min(warmup_epochs, epochs), grad_clip_norm=grad_clip,
                        time_budget_s=time_budget_s)
        config = TrainConfig(
            phase=phase, db=db, out=out, model=model, name=name,
            train=_selection(split, cities, where), val=_selection(val_split, val_cities, val_where),
            recipe=recipe, init=init, allow_partial_init=allow_partial_init, seed=seed, workers=workers,
            bf16=bf16, device=device,
        )
    except ValueError as exc:
        raise FmaeError(str(exc)) from None
    Database(db).require()
    try:
        train(config, resume=resume, console=console)
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


def _size(size: str, drop_path: float, pretrain: bool):
    from fmae_eval.models import sizes

    try:
        return sizes.pretrain_config(size, drop_path) if pretrain else sizes.forecast_config(size, drop_path)
    except ValueError as exc:
        raise FmaeError(f"--size {size}: {exc}") from None


@app.command("pretrain")
def pretrain(
    db: DbOption, out: Out, name: Name = None,
    split: Split = "train", cities: Cities = None, where: Where = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: Size = "paper", epochs: Epochs = 60, batch_size: BatchSize = 128, lr: Lr = 1e-3, min_lr: MinLr = 1e-6,
    weight_decay: WeightDecay = 1e-4, warmup_epochs: Warmup = 10, grad_clip: GradClip = 5.0,
    drop_path: DropPath = 0.2, time_budget_s: TimeBudget = None, seed: Seed = 0, workers: Workers = 0,
    bf16: Bf16 = False, device: Device = None, resume: Resume = False,
) -> None:
    """Pre-train the masked autoencoder (history / future / lane reconstruction).

    Each epoch writes `last.ckpt`, `best.ckpt` (lowest validation loss) and the resumable
    `state.pt`, and one row of `train_epochs`. Fine-tune from it with `fmae train finetune --init
    OUT/last.ckpt`. Defaults are the paper's recipe: AdamW, lr 1e-3, weight decay 1e-4, 10 warm-up
    epochs then cosine decay to 1e-6, gradient clipping at 5, batch 128, 60 epochs, drop path 0.2.
    """
    options = locals()
    with _errors():
        _run("pretrain", _size(size, drop_path, True), **options)


@app.command("finetune")
def finetune(
    db: DbOption, out: Out,
    init: Annotated[Path, typer.Option(help="Pre-training checkpoint: fmae's own (`fmae train pretrain`) or the "
                                       "paper's Lightning MAE checkpoint.", exists=True, dir_okay=False)],
    allow_partial_init: Annotated[bool, typer.Option("--allow-partial-init", help="Accept a checkpoint that lacks "
                                                     "some encoder tensors (they stay at init).")] = False,
    name: Name = None,
    split: Split = "train", cities: Cities = None, where: Where = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    epochs: Epochs = 60, batch_size: BatchSize = 128, lr: Lr = 1e-3, min_lr: MinLr = 1e-6,
    weight_decay: WeightDecay = 1e-4, warmup_epochs: Warmup = 10, grad_clip: GradClip = 5.0,
    drop_path: DropPath = 0.2, time_budget_s: TimeBudget = None, seed: Seed = 0, workers: Workers = 0,
    bf16: Bf16 = False, device: Device = None, resume: Resume = False,
) -> None:
    """Fine-tune the forecasting model from a pre-trained encoder.

    The encoder's sizes come from the checkpoint. The run reports how many tensors were taken
    from it and which were left at their initial values (all in the run folder's
    `transfer.json`, counts in `train_runs`), and fails if no encoder tensor matched. Loss:
    winner-take-all smooth-L1 over 6 modes + cross-entropy of the mode logits + smooth-L1 of the
    other agents' forecasts. `best.ckpt` has the lowest validation minFDE (K=6).
    """
    options = locals()
    from trainers.finetune import read_init

    with _errors():
        _run("finetune", read_init(init, drop_path).model_config, **options)


@app.command("scratch")
def scratch(
    db: DbOption, out: Out, name: Name = None,
    split: Split = "train", cities: Cities = None, where: Where = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: Size = "paper", epochs: Epochs = 60, batch_size: BatchSize = 128, lr: Lr = 1e-3, min_lr: MinLr = 1e-6,
    weight_decay: WeightDecay = 1e-4, warmup_epochs: Warmup = 10, grad_clip: GradClip = 5.0,
    drop_path: DropPath = 0.2, time_budget_s: TimeBudget = None, seed: Seed = 0, workers: Workers = 0,
    bf16: Bf16 = False, device: Device = None, resume: Resume = False,
) -> None:
    """Train the forecasting model from random initialisation (the paper's baseline).

    Same loss, recipe and outputs as `fmae train finetune`. Generalisation across cities, as in
    the paper: `--cities miami,pittsburgh,austin --val-cities dearborn,palo-alto,washington-dc`.
    """
    options = locals()
    with _errors():
        _run("scratch", _size(size, drop_path, False), **options)
