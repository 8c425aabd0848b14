"""Fine-tuning's start: the encoder of a pre-training checkpoint, transferred and accounted for.

The checkpoint may be the project's own (``fmae train pretrain``; the encoder's
sizes come from its stored config) or the paper's PyTorch Lightning file (the
paper's default sizes). Every encoder tensor must match by name and shape
(unless ``allow_partial``), and at least one always must; the heads stay at
their initial values. What was taken and what was not is returned, never
thrown away.

The checkpoint is read from disk once per run: ``read_init`` reads it (the command needs its
encoder's sizes before the run's config exists) and keeps what it read in the ``InitCheckpoint``,
which the run's ``TrainConfig.init_checkpoint`` carries to ``transfer_encoder``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from torch import nn

from fmae_eval.models import read_checkpoint
from fmae_eval.models.checkpoint import (
    CheckpointError,
    EncoderTransfer,
    LoadedCheckpoint,
    load_pretrained_encoder,
)
from fmae_eval.models.config import ModelConfig
from fmae_eval.models.kinds import MODEL_KINDS
from fmae_eval.models.sizes import PAPER_DROP_PATH, config_steps, with_steps
from fmae_eval.tasks import SINGLE_AGENT, get_task


@dataclass(frozen=True)
class InitCheckpoint:
    """The checkpoint a fine-tune starts from: path, format (fmae, lightning, state_dict), the model config it fits."""
    path: Path
    source_format: str  # fmae, lightning or state_dict
    model_config: ModelConfig  # the forecasting model (of the task: its kind's for_encoder) that fits its encoder
    # what was read from ``path`` (its tensors), so that the transfer does not read the file again
    checkpoint: LoadedCheckpoint | None = field(default=None, repr=False, compare=False)

    @property
    def description(self) -> str:
        """The checkpoint for messages: "<path> (<format> format)"."""
        return f"{self.path} ({self.source_format} format)"


def _read_pretrain(path: Path) -> LoadedCheckpoint:
    loaded = read_checkpoint(path)
    if not MODEL_KINDS[loaded.info.model_kind].pretraining:
        raise CheckpointError(
            f"{path}: is a {loaded.info.model_kind} checkpoint, but fine-tuning starts from a pre-training one "
            "(from `fmae train pretrain`, or the paper's MAE checkpoint); use `fmae predict` for a trained forecaster"
        )
    return loaded


def read_init(path: Path, drop_path: float = PAPER_DROP_PATH, task: str = SINGLE_AGENT) -> InitCheckpoint:
    """Check that ``path`` is a pre-training checkpoint; the forecasting config (multi-agent: the
    multi-agent model's) that fits its encoder."""
    loaded = _read_pretrain(path)
    wanted = get_task(task)
    steps = config_steps(loaded.info.model_config)
    if steps != (wanted.history_steps, wanted.future_steps):
        raise CheckpointError(
            f"{path}: was pre-trained on scenes of {steps[0]} history + {steps[1]} future steps, but the {task} task's "
            f"have {wanted.history_steps} + {wanted.future_steps}; pre-train on the task's scenes "
            f"(`fmae train pretrain --task {task}`)")
    fit = MODEL_KINDS[wanted.model_kind].for_encoder
    if fit is None:  # cannot happen: every task's kind forecasts (tests/test_tasks.py)
        raise CheckpointError(f"{path}: the {task} task's model cannot be fine-tuned from an encoder")
    config = with_steps(fit(loaded.info.model_config.encoder, drop_path), *steps)
    return InitCheckpoint(path, loaded.info.source_format, config, loaded)


def transfer_encoder(model: nn.Module, init: Path | InitCheckpoint,
                     allow_partial: bool = False) -> tuple[EncoderTransfer, str]:
    """Load the encoder of ``init`` (a checkpoint file, read once here, or one ``read_init`` read:
    not read again) into ``model`` (a forecasting kind's network); raises if nothing (or, strict, not
    everything) matched.

    Returns what was transferred and the checkpoint's format (fmae, lightning or state_dict).
    """
    if isinstance(init, InitCheckpoint) and init.checkpoint is not None:
        loaded = init.checkpoint
    else:
        loaded = _read_pretrain(init.path if isinstance(init, InitCheckpoint) else init)  # our wrong-kind message
    return load_pretrained_encoder(model, loaded, allow_partial=allow_partial), loaded.info.source_format


def transfer_report(transfer: EncoderTransfer, path: Path, source_format: str) -> dict[str, object]:
    """Counts and full name lists, as written to the run's transfer.json."""
    return {
        "checkpoint": str(path),
        "format": source_format,
        "loaded_count": len(transfer.loaded),
        "left_at_init_count": len(transfer.left_at_init),
        "ignored_count": len(transfer.ignored),
        "loaded": list(transfer.loaded),
        "left_at_init": list(transfer.left_at_init),
        "ignored": list(transfer.ignored),
    }


def transfer_summary(transfer: EncoderTransfer) -> str:
    """One line: counts plus the top-level modules left at init."""
    tops = sorted({name.split(".", 1)[0] for name in transfer.left_at_init})
    return (f"{len(transfer.loaded)} tensors taken from the pre-trained encoder, {len(transfer.left_at_init)} left at "
            f"their initial values ({', '.join(tops) or 'none'}), {len(transfer.ignored)} checkpoint tensors unused")
