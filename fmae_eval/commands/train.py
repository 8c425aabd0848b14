"""`fmae train pretrain|finetune|scratch`: train Forecast-MAE models on the database's scenarios.

The same command runs alone or as each process of
`torchrun --nproc_per_node N -m fmae_eval train ...` (DistributedDataParallel).
"""

from __future__ import annotations

import contextlib
import enum
import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from fmae_eval.commands.common import EXIT_USAGE, console, err_console, user_errors
from fmae_eval.commands.options import (
    DEFAULT_TASK,
    BatchSizeOption,
    Bf16Option,
    BnRealLanesOption,
    DbOption,
    Device,
    DeviceOption,
    DropPathOption,
    LrOption,
    MaeExcludePaddingOption,
    ModelSize,
    ReferenceStepOption,
    SeedOption,
    SizeOption,
    TaskOption,
    TrainCities,
    TrainSplit,
    TrainWhere,
    ValCities,
    ValSplit,
    ValWhere,
    WorkersOption,
    selection,
)
from fmae_eval.errors import FmaeError
from fmae_eval.stopping import StopRequest, stop_on_signals, stopped_by
from fmae_eval.vocabulary import TRAINING_SETTING_BY_NAME

app = typer.Typer(
    help="Train Forecast-MAE: masked-autoencoder pre-training, fine-tuning from it, or forecasting from scratch. "
    "The features the selected scenarios lack are built first. "
    "Runs under `torchrun --nproc_per_node N -m fmae_eval train ...` unchanged.",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)

Out = Annotated[Path, typer.Option("--out", help="Run folder to create, e.g. runs/NAME (must not exist; it is "
                                   "built in runs/.NAME.partial and renamed when training finishes).", file_okay=False)]
Name = Annotated[Optional[str], typer.Option(help="Run name in train_runs (default: the --out folder name).")]
Epochs = Annotated[int, typer.Option(help="Training epochs.", min=1)]
MinLr = Annotated[float, typer.Option(help="Learning rate at the end of the cosine decay.", min=0.0)]
WeightDecay = Annotated[float, typer.Option(help="AdamW weight decay of Linear/Conv/attention weights.", min=0.0)]
Warmup = Annotated[int, typer.Option(help="Epochs of linear learning-rate warm-up.", min=0)]
GradClip = Annotated[float, typer.Option(help="Clip the gradient norm to this.", min=0.0)]
TimeBudget = Annotated[Optional[float], typer.Option("--time-budget-s", help="Stop after the epoch that passes "
                                                     "this many seconds (default: run every epoch).", min=0.0)]
Resume = Annotated[bool, typer.Option("--resume", help="Continue the unfinished run of --out from its last "
                                      "epoch, with the same result as an uninterrupted run.")]


class Masking(str, enum.Enum):
    """The strategies of fmae_eval/models/masking_strategies.py (a test keeps the two equal), spelled out
    here so that `fmae --help` does not import torch."""

    lane_mask = "lane-mask"
    lane_mask_future_input = "lane-mask+future-input"
    history_mask_future_input = "history-mask+future-input"
    history_mask_lane_mask_future_input = "history-mask+lane-mask+future-input"
    lane_mask_future_input_future_mask = "lane-mask+future-input+future-mask"
    complementary = "complementary"


def _setting_option(name: str, annotation: Any) -> Any:
    """The flag of a training setting: its help and bounds from fmae_eval/vocabulary.py TRAINING_SETTINGS."""
    spec = TRAINING_SETTING_BY_NAME[name]
    return Annotated[annotation, typer.Option(help=spec.flag_help, min=spec.min, max=spec.max)]


# the paper's variants and ablations (trainers/variants.py applies them)
HistoryMaskRatio = _setting_option("history-mask-ratio", float)
LaneMaskRatio = _setting_option("lane-mask-ratio", float)
MaskingOption = _setting_option("masking", Masking)
DepthOption = _setting_option("depth", Optional[int])
DecoderDepth = _setting_option("decoder-depth", Optional[int])
LossWeights = _setting_option("loss-weights", str)
NumModes = _setting_option("num-modes", int)


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """Rank 0 (or a lone process) prints `error: ...`; the other torchrun ranks exit quietly."""
    if _is_main_process():
        with user_errors():
            yield
        return
    try:
        yield
    except FmaeError:
        raise typer.Exit(EXIT_USAGE) from None


def _is_main_process() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def _train(config, resume: bool) -> None:
    """Train as `config` says (every torchrun rank runs this); rank 0 prints the result on stdout."""
    from fmae_eval import api

    config.db.require()
    # SIGTERM (a scheduler's stop) ends a single-process run as Ctrl-C does: the line saying what is kept
    # and how to resume, exit 143. Under torchrun its agent's SIGTERM keeps its default: a rank blocked
    # in a collective would not run a Python handler
    single = int(os.environ.get("WORLD_SIZE", "1")) == 1
    with stop_on_signals((signal.SIGTERM,)) if single else contextlib.nullcontext(StopRequest()) as request:
        try:
            result = api.train(config, resume=resume, console=err_console)
        except BaseException as exc:
            stopped = stopped_by(exc, request)  # Ctrl-C (130) or SIGTERM (143)
            if stopped is None:
                raise
            raise typer.Exit(stopped.exit_code) from None
    if _is_main_process():
        console.print(result.describe(), highlight=False, markup=False)


@app.command("pretrain")
def pretrain(
    db: DbOption, out: Out, name: Name = None,
    split: TrainSplit = "train", cities: TrainCities = None, where: TrainWhere = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: SizeOption = ModelSize.paper, epochs: Epochs = 60, batch_size: BatchSizeOption = 128, lr: LrOption = 1e-3,
    min_lr: MinLr = 1e-6, weight_decay: WeightDecay = 1e-4, warmup_epochs: Warmup = 10, grad_clip: GradClip = 5.0,
    drop_path: DropPathOption = 0.2, time_budget_s: TimeBudget = None, seed: SeedOption = 0,
    workers: WorkersOption = 0, bf16: Bf16Option = False, device: DeviceOption = Device.auto, resume: Resume = False,
    bn_real_lanes_only: BnRealLanesOption = False, mae_exclude_padding: MaeExcludePaddingOption = False,
    reference_step: ReferenceStepOption = False,
    history_mask_ratio: HistoryMaskRatio = 0.5, lane_mask_ratio: LaneMaskRatio = 0.5,
    masking: MaskingOption = Masking.complementary, depth: DepthOption = None, decoder_depth: DecoderDepth = None,
    loss_weights: LossWeights = "1,1,0.35", task: TaskOption = DEFAULT_TASK,
) -> None:
    """Pre-train the masked autoencoder (history / future / lane reconstruction).

    `--task` picks the scenes: those of the task's features and its step layout (`--task womd`: WOMD's
    11 + 80 steps, the WOMD features; the single-agent task's features for the other two).

    Each epoch writes `last.ckpt`, `best.ckpt` (lowest validation loss) and the resumable
    `state.pt`, and one row of `train_epochs`. Fine-tune from it with `fmae train finetune --init
    OUT/last.ckpt`. Defaults are the paper's recipe: AdamW, lr 1e-3, weight decay 1e-4, 10 warm-up
    epochs then cosine decay to 1e-6, gradient clipping at 5, batch 128, 60 epochs, drop path 0.2.
    The paper's ablations are flags: `--history-mask-ratio`, `--lane-mask-ratio`, `--masking`,
    `--depth`, `--decoder-depth`, `--loss-weights` (all recorded in the checkpoint and `train_runs`).
    """
    from fmae_eval import api

    with _errors():
        config = api.training_config(
            "pretrain", db, out, name=name, train=selection(split, cities, where),
            val=selection(val_split, val_cities, val_where), size=size.value, epochs=epochs, batch_size=batch_size,
            lr=lr, min_lr=min_lr, weight_decay=weight_decay, warmup_epochs=warmup_epochs, grad_clip=grad_clip,
            time_budget_s=time_budget_s, drop_path=drop_path, seed=seed, workers=workers, bf16=bf16,
            device=device.torch_device(), reference_step=reference_step, bn_real_lanes_only=bn_real_lanes_only,
            mae_exclude_padding=mae_exclude_padding, task=task.value,
            settings={"history-mask-ratio": history_mask_ratio, "lane-mask-ratio": lane_mask_ratio,
                      "masking": masking.value, "depth": depth, "decoder-depth": decoder_depth,
                      "loss-weights": loss_weights})
        _train(config, resume)


@app.command("finetune")
def finetune(
    db: DbOption, out: Out,
    init: Annotated[Path, typer.Option(help="Pre-training checkpoint: fmae's own (`fmae train pretrain`) or the "
                                       "paper's Lightning MAE checkpoint.", exists=True, dir_okay=False)],
    allow_partial_init: Annotated[bool, typer.Option("--allow-partial-init", help="Accept a checkpoint that lacks "
                                                     "some encoder tensors (they stay at init).")] = False,
    name: Name = None,
    split: TrainSplit = "train", cities: TrainCities = None, where: TrainWhere = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    epochs: Epochs = 60, batch_size: BatchSizeOption = 128, lr: LrOption = 1e-3, min_lr: MinLr = 1e-6,
    weight_decay: WeightDecay = 1e-4, warmup_epochs: Warmup = 10, grad_clip: GradClip = 5.0,
    drop_path: DropPathOption = 0.2, time_budget_s: TimeBudget = None, seed: SeedOption = 0,
    workers: WorkersOption = 0, bf16: Bf16Option = False, device: DeviceOption = Device.auto, resume: Resume = False,
    bn_real_lanes_only: BnRealLanesOption = False, reference_step: ReferenceStepOption = False,
    num_modes: NumModes = 6, task: TaskOption = DEFAULT_TASK,
) -> None:
    """Fine-tune the forecasting model from a pre-trained encoder.

    `--task multi-agent` trains the multi-agent model instead (every scored track, 6 joint modes;
    joint winner-take-all loss, `best.ckpt` by validation AvgMinFDE6) on the multi-agent features.

    The encoder's sizes come from the checkpoint. The run reports how many tensors were taken
    from it and which were left at their initial values (all in the run folder's
    `transfer.json`, counts in `train_runs`), and fails if no encoder tensor matched. Loss:
    winner-take-all smooth-L1 over 6 modes + cross-entropy of the mode logits + smooth-L1 of the
    other agents' forecasts. `best.ckpt` has the lowest validation minFDE (K=6).
    """
    from fmae_eval import api

    with _errors():
        config = api.training_config(
            "finetune", db, out, name=name, train=selection(split, cities, where),
            val=selection(val_split, val_cities, val_where), init=init, allow_partial_init=allow_partial_init,
            task=task.value, epochs=epochs, batch_size=batch_size, lr=lr, min_lr=min_lr, weight_decay=weight_decay,
            warmup_epochs=warmup_epochs, grad_clip=grad_clip, time_budget_s=time_budget_s, drop_path=drop_path,
            seed=seed, workers=workers, bf16=bf16, device=device.torch_device(), reference_step=reference_step,
            bn_real_lanes_only=bn_real_lanes_only, settings={"num-modes": num_modes})
        _train(config, resume)


@app.command("scratch")
def scratch(
    db: DbOption, out: Out, name: Name = None,
    split: TrainSplit = "train", cities: TrainCities = None, where: TrainWhere = None,
    val_split: ValSplit = "val", val_cities: ValCities = None, val_where: ValWhere = None,
    size: SizeOption = ModelSize.paper, epochs: Epochs = 60, batch_size: BatchSizeOption = 128, lr: LrOption = 1e-3,
    min_lr: MinLr = 1e-6, weight_decay: WeightDecay = 1e-4, warmup_epochs: Warmup = 10, grad_clip: GradClip = 5.0,
    drop_path: DropPathOption = 0.2, time_budget_s: TimeBudget = None, seed: SeedOption = 0,
    workers: WorkersOption = 0, bf16: Bf16Option = False, device: DeviceOption = Device.auto, resume: Resume = False,
    bn_real_lanes_only: BnRealLanesOption = False, reference_step: ReferenceStepOption = False,
    depth: DepthOption = None, num_modes: NumModes = 6, task: TaskOption = DEFAULT_TASK,
) -> None:
    """Train the forecasting model from random initialisation (the paper's baseline).

    `--task multi-agent` trains the multi-agent model (see `fmae train finetune --help`).

    Same loss, recipe and outputs as `fmae train finetune`. Generalisation across cities, as in
    the paper: `--cities miami,pittsburgh,austin --val-cities dearborn,palo-alto,washington-dc`.
    """
    from fmae_eval import api

    with _errors():
        config = api.training_config(
            "scratch", db, out, name=name, train=selection(split, cities, where),
            val=selection(val_split, val_cities, val_where), size=size.value, task=task.value, epochs=epochs,
            batch_size=batch_size, lr=lr, min_lr=min_lr, weight_decay=weight_decay, warmup_epochs=warmup_epochs,
            grad_clip=grad_clip, time_budget_s=time_budget_s, drop_path=drop_path, seed=seed, workers=workers,
            bf16=bf16, device=device.torch_device(), reference_step=reference_step,
            bn_real_lanes_only=bn_real_lanes_only, settings={"depth": depth, "num-modes": num_modes})
        _train(config, resume)
