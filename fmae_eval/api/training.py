"""A training run's config from its options: `training_config`, with the checks of `fmae train`, builds
what `train` runs (one pre-training, fine-tuning or scratch run)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.errors import FmaeError
from fmae_eval.tasks import SINGLE_AGENT, TASKS

if TYPE_CHECKING:
    from fmae_eval.models.config import ModelConfig
    from trainers.config import TrainConfig

PRETRAIN_KIND = "pretrain"  # the model kind of pre-training (the masked autoencoder); the others: Task.model_kind


def _sized_model(size: str, drop_path: float, model_kind: str) -> "ModelConfig":
    """The named size's config of a model kind ("pretrain": the MAE; else a Task.model_kind): its
    ``ModelKind.sized`` (fmae_eval/models/kinds.py)."""
    from fmae_eval.models.kinds import MODEL_KINDS

    try:
        return MODEL_KINDS[model_kind].sized(size, drop_path)
    except ValueError as exc:
        raise FmaeError(f"--size {size}: {exc}") from None


def _with_training_options(model: "ModelConfig", bn_real_lanes_only: bool, mae_exclude_padding: bool) -> "ModelConfig":
    """The model config with the options that choose between the paper code's training computation and
    the corrected one (``EncoderConfig.bn_real_lanes_only``, ``PretrainConfig.mae_exclude_padding``)."""
    from fmae_eval.models.config import PretrainConfig

    model = dataclasses.replace(model, encoder=dataclasses.replace(model.encoder,
                                                                   bn_real_lanes_only=bn_real_lanes_only))
    if isinstance(model, PretrainConfig):
        model = dataclasses.replace(model, mae_exclude_padding=mae_exclude_padding)
    return model


def training_config(phase: str, db: str | Path | Database, out: str | Path, *, name: str | None = None,
                    train: ScenarioSelection | None = None, val: ScenarioSelection | None = None,
                    size: str = "paper", init: str | Path | None = None, allow_partial_init: bool = False,
                    task: str = SINGLE_AGENT, epochs: int = 60, batch_size: int = 128, lr: float = 1e-3,
                    min_lr: float = 1e-6, weight_decay: float = 1e-4, warmup_epochs: int = 10, grad_clip: float = 5.0,
                    time_budget_s: float | None = None, drop_path: float = 0.2, seed: int = 0, workers: int = 0,
                    bf16: bool = False, device: str | None = None, reference_step: bool = False,
                    bn_real_lanes_only: bool = False, mae_exclude_padding: bool = False,
                    settings: Mapping[str, Any] | None = None) -> "TrainConfig":
    """`fmae train PHASE`'s config: `phase` "pretrain", "finetune" (from the pre-training checkpoint `init`,
    read here once; the encoder's sizes come from it) or "scratch", writing the run folder `out` and the
    train_runs row `name` (default: the folder's name); pass it to `train`.

    `train` / `val`: the training and validation scenarios (default: splits train and val). `size`: a
    named size (fmae_eval/models/sizes.py) of the pre-training or scratch model; `task`: the task a
    finetune or scratch run forecasts. The recipe's warm-up is capped at `epochs`. `settings`: the
    paper's variants and ablations by their names in fmae_eval/vocabulary.py TRAINING_SETTINGS
    ("history-mask-ratio", "masking", "num-modes", ...), each a value or its text; None values keep the
    size's. Raises FmaeError naming the value that the configs refuse.
    """
    from fmae_eval.models.sizes import with_steps
    from trainers.config import Recipe, TrainConfig
    from trainers.finetune import read_init
    from trainers.variants import apply_variant, parse_value

    TASKS[task].built("model")  # a task without its model kind cannot be trained for yet
    init_checkpoint = None
    if init is not None:
        init_checkpoint = read_init(Path(init), drop_path, task)  # the one read of the file in this run
        model: ModelConfig = init_checkpoint.model_config
    else:
        model = _sized_model(size, drop_path, PRETRAIN_KIND if phase == PRETRAIN_KIND else TASKS[task].model_kind)
    try:
        # the step layout is the task's (the pre-training model's too: its scenes are the task's)
        model = with_steps(model, TASKS[task].history_steps, TASKS[task].future_steps)
        model = _with_training_options(model, bn_real_lanes_only, mae_exclude_padding)
        parsed = {setting: parse_value(setting, value) if isinstance(value, str) else value
                  for setting, value in (settings or {}).items() if value is not None}
        model = apply_variant(model, parsed, phase)
        recipe = Recipe(epochs=epochs, batch_size=batch_size, lr=lr, min_lr=min_lr, weight_decay=weight_decay,
                        warmup_epochs=min(warmup_epochs, epochs), grad_clip_norm=grad_clip, time_budget_s=time_budget_s)
        return TrainConfig(
            phase=phase, db=db if isinstance(db, Database) else Database(db), out=Path(out), model=model, name=name,
            train=train if train is not None else ScenarioSelection(split="train"),
            val=val if val is not None else ScenarioSelection(split="val"), recipe=recipe,
            init=None if init is None else Path(init), allow_partial_init=allow_partial_init, seed=seed,
            workers=workers, bf16=bf16, device=device, reference_step=reference_step, init_checkpoint=init_checkpoint)
    except ValueError as exc:
        raise FmaeError(str(exc)) from None
