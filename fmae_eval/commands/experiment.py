"""`fmae experiment pretrain-vs-scratch` (the paper's Table 3 comparison), `fmae experiment sweep`
(a grid of the paper's variants and ablations) and `fmae experiment paper-ablations` (the paper's
ablation tables beside its published values), each in one command."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import (
    BatchSizeOption,
    Bf16Option,
    DbOption,
    Device,
    DeviceOption,
    DropPathOption,
    LrOption,
    ModelSize,
    SeedOption,
    SizeOption,
    TrainCities,
    TrainSplit,
    TrainWhere,
    ValCities,
    ValSplit,
    ValWhere,
    WorkersOption,
    selection,
)
from fmae_eval.output import print_wide
from fmae_eval.vocabulary import vary_help

app = typer.Typer(help="Experiments made of several training runs.", no_args_is_help=True,
                  rich_markup_mode="markdown")


# the options every experiment shares that fmae_eval/commands/options.py does not hold
WarmupEpochsOption = Annotated[int, typer.Option(help="Warm-up epochs of every run (at most its epochs).", min=0)]
TimeBudgetOption = Annotated[Optional[float], typer.Option(
    "--time-budget-s", help="Wall-clock budget of each run: it stops after the epoch that passes it.", min=0.0)]


@app.command("pretrain-vs-scratch")
def pretrain_vs_scratch(
    db: DbOption,
    out: Annotated[Path, typer.Option("--out", help="Experiment folder to create; holds the pretrain/, finetune/ "
                                      "and scratch/ runs and results.json.", file_okay=False)],
    split: TrainSplit = "train", cities: TrainCities = None, where: TrainWhere = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: SizeOption = ModelSize.small,
    pretrain_epochs: Annotated[int, typer.Option(help="Pre-training epochs.", min=1)] = 60,
    finetune_epochs: Annotated[int, typer.Option(help="Fine-tuning epochs.", min=1)] = 60,
    scratch_epochs: Annotated[Optional[int], typer.Option(
        help="Epochs from scratch (default: --finetune-epochs, as in the paper; pass pretrain + finetune epochs, "
        "and no --time-budget-s, for equal compute: the table counts each row's training samples).", min=1)] = None,
    warmup_epochs: WarmupEpochsOption = 10,
    time_budget_s: TimeBudgetOption = None,
    batch_size: BatchSizeOption = 128, lr: LrOption = 1e-3, drop_path: DropPathOption = 0.2, seed: SeedOption = 0,
    workers: WorkersOption = 0, bf16: Bf16Option = False, device: DeviceOption = Device.auto,
) -> None:
    """Pre-train + fine-tune against training from scratch on the same data and recipe.

    Builds the features the selections lack first. Prints minADE/minFDE/MR at K=6 on the validation scenarios for the constant-velocity
    baseline, the model trained from scratch and the fine-tuned one (each forecaster's final
    epoch), like Table 3 of the paper, with each row's compute (training samples seen, pre-training
    included) and a line saying whether the two are at equal compute, and writes them to OUT/results.json. A quick CPU run on
    synthetic data: `--size small --pretrain-epochs 4 --finetune-epochs 4 --warmup-epochs 1`.
    """
    from fmae_eval import api

    with user_errors():
        result = api.pretrain_vs_scratch(
            db, out, train=selection(split, cities, where), val=selection(val_split, val_cities, val_where),
            size=size.value, pretrain_epochs=pretrain_epochs, finetune_epochs=finetune_epochs,
            scratch_epochs=scratch_epochs, warmup_epochs=warmup_epochs, time_budget_s=time_budget_s,
            batch_size=batch_size, lr=lr, drop_path=drop_path, seed=seed, workers=workers, bf16=bf16,
            device=device.torch_device(), console=err_console)
    print_wide(console, result.table)


Vary = Annotated[list[str], typer.Option("--vary", help=vary_help())]


class SweepPhase(str, enum.Enum):
    """`--phase` of a sweep: pre-train then fine-tune, or train from scratch."""
    pretrain_finetune = "pretrain+finetune"
    scratch = "scratch"


@app.command("sweep")
def sweep_command(
    db: DbOption,
    out: Annotated[Path, typer.Option("--out", help="Sweep folder: created, or, holding the same sweep, continued "
                                      "(variants finished before are not trained again).", file_okay=False)],
    vary: Vary,
    phase: Annotated[SweepPhase, typer.Option(help="Each variant is pre-trained then fine-tuned, or trained from "
                                              "scratch.")] = SweepPhase.pretrain_finetune,
    name: Annotated[Optional[str], typer.Option(help="Sweep name in sweep_results, prefix of its train_runs and "
                                                "prediction runs (default: the --out folder name).")] = None,
    split: TrainSplit = "train", cities: TrainCities = None, where: TrainWhere = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: SizeOption = ModelSize.small,
    pretrain_epochs: Annotated[int, typer.Option(help="Pre-training epochs of each variant.", min=1)] = 60,
    finetune_epochs: Annotated[int, typer.Option(help="Fine-tuning epochs of each variant.", min=1)] = 60,
    scratch_epochs: Annotated[int, typer.Option(help="Epochs of each variant from scratch.", min=1)] = 60,
    warmup_epochs: WarmupEpochsOption = 10,
    time_budget_s: TimeBudgetOption = None,
    batch_size: BatchSizeOption = 128, lr: LrOption = 1e-3, drop_path: DropPathOption = 0.2, seed: SeedOption = 0,
    workers: WorkersOption = 0, bf16: Bf16Option = False, device: DeviceOption = Device.auto,
) -> None:
    """Train every variant of a grid of the paper's settings and print the paper-style table.

    Each variant (the cartesian product of the --vary values) is pre-trained and fine-tuned (or
    trained from scratch) with the same recipe; its last epoch's forecaster predicts the
    validation scenarios (prediction run SWEEP-NN, as `fmae predict` would), and the table of
    minADE6, minFDE6, MR6 and brier-minFDE6, with the constant-velocity baseline first, is printed
    and stored in the sweep_results table. Stopped (Ctrl-C, kill), the same command continues it.
    Example: `--vary history-mask-ratio=0.2,0.5,0.8 --size tiny --pretrain-epochs 2 --finetune-epochs 2`.
    """
    from fmae_eval import api

    with user_errors():
        try:
            result = api.sweep(
                db, out, vary, phase=phase.value, name=name, train=selection(split, cities, where),
                val=selection(val_split, val_cities, val_where), size=size.value, pretrain_epochs=pretrain_epochs,
                finetune_epochs=finetune_epochs, scratch_epochs=scratch_epochs, warmup_epochs=warmup_epochs,
                time_budget_s=time_budget_s, batch_size=batch_size, lr=lr, drop_path=drop_path, seed=seed,
                workers=workers, bf16=bf16, device=device.torch_device(), console=err_console)
        except KeyboardInterrupt:
            raise typer.Exit(130) from None
    print_wide(console, result.table)


class AblationTable(str, enum.Enum):
    """`--table` of paper-ablations (fmae_eval/experiments/paper_ablations.py TABLES; a test keeps them equal)."""
    masking = "masking"
    depth = "depth"
    mask_ratio = "mask-ratio"


def _ratios(text: str | None) -> list[float] | None:
    """--ratios 0.2,0.5 -> [0.2, 0.5]; a one-line error for anything but numbers."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"{text!r}: give ratios separated by commas, e.g. 0.2,0.5",
                                 param_hint="--ratios") from None


@app.command("paper-ablations")
def paper_ablations_command(
    db: DbOption,
    out: Annotated[Path, typer.Option("--out", help="Experiment folder: a sweep folder per seed and phase; "
                                      "continued if it exists.", file_okay=False)],
    table: Annotated[AblationTable, typer.Option(help="The paper's table: masking (its six masking strategies), "
                                                 "depth (encoder depth 2..5) or mask-ratio (its mask-ratio "
                                                 "figure: history ratio 0.2..0.8 and lane ratio 0.1..0.8, the "
                                                 "other at 0.5; draw it with fmae viz ablation).")
                     ] = AblationTable.masking,
    epochs_scale: Annotated[float, typer.Option("--epochs-scale", help="Scale of the paper's ablation epochs "
                                                "(pre-training 40, fine-tuning and scratch 30; at least 1 each).",
                                                min=0.0)] = 1.0,
    seeds: Annotated[int, typer.Option(help="Runs per row (seeds --seed, --seed + 1, ...): the table shows "
                                       "their mean and its 95 % t-interval over the seeds.", min=1)] = 1,
    ratios: Annotated[Optional[str], typer.Option(help="mask-ratio only: train only these points of the curves "
                                                  "(e.g. 0.2,0.5; default: all).")] = None,
    depth: Annotated[int, typer.Option(help="Encoder depth of every row but the depth table's (the paper's: 4).",
                                       min=1)] = 4,
    decoder_depth: Annotated[int, typer.Option(help="MAE decoder depth (the paper's: 4).", min=1)] = 4,
    name: Annotated[Optional[str], typer.Option(help="Prefix of the sweeps, train_runs and prediction runs "
                                                "(default: the --out folder name).")] = None,
    split: TrainSplit = "train", cities: TrainCities = None, where: TrainWhere = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: SizeOption = ModelSize.small,
    warmup_epochs: WarmupEpochsOption = 10,
    time_budget_s: TimeBudgetOption = None,
    batch_size: BatchSizeOption = 128, lr: LrOption = 1e-3, drop_path: DropPathOption = 0.2, seed: SeedOption = 0,
    workers: WorkersOption = 0, bf16: Bf16Option = False, device: DeviceOption = Device.auto,
) -> None:
    """Train the rows of one of the paper's ablation tables and print it beside the paper's values.

    Every row (and the model trained from scratch) is pre-trained and fine-tuned with the paper's
    ablation recipe (epochs scaled by --epochs-scale, ratios 0.5 / 0.5), --seeds times; each final
    forecaster predicts the validation scenarios (ordinary prediction runs, as `fmae predict`). The
    table is printed in the paper's layout, each metric's published value beside the measured one.
    With --seeds N each measured value is the mean over the seeds and its 95 % t-interval. The
    mask-ratio figure has no published numbers: the scratch row's values stand beside the measured ones.
    A quick CPU run on synthetic data: `--size tiny --epochs-scale 0.03 --depth 1 --decoder-depth 1`.
    """
    from fmae_eval import api

    points = _ratios(ratios)
    with user_errors():
        try:
            result = api.paper_ablations(
                db, out, table=table.value, train=selection(split, cities, where),
                val=selection(val_split, val_cities, val_where), size=size.value, epochs_scale=epochs_scale,
                seeds=seeds, seed=seed, depth=depth, decoder_depth=decoder_depth, warmup_epochs=warmup_epochs,
                time_budget_s=time_budget_s, batch_size=batch_size, lr=lr, drop_path=drop_path, workers=workers,
                bf16=bf16, device=device.torch_device(), name=name, ratios=points,
                console=err_console)
        except KeyboardInterrupt:
            raise typer.Exit(130) from None
    print_wide(console, result.table)
