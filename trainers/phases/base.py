"""What a Phase is: the training half of a model kind (its step's losses, its validation and its epoch
line). Each kind's Phase is the ``PHASE`` of a module of this folder named as the kind;
``trainers.phases`` reads them into ``PHASES``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

import torch
from torch import Tensor, nn

Batches = Iterable[dict[str, Any]]  # collated batches, as ``collate`` returns them


@dataclass(frozen=True)
class Phase:
    """``step(model, batch)`` -> {"loss", *terms}; ``validate`` -> metrics; ``best_metric`` is minimised.

    ``step`` calls whatever it is given as the model's forward (``engine.train_one_epoch``: the model or
    its fast training path, ``fmae_eval.models.fast.training_forward``); ``validate`` likewise the eval-mode
    model's forward (``engine.evaluate``: the model or its fast eval path, ``fmae_eval.models.fast.evaluation_forward``).
    """

    kind: str  # a key of fmae_eval.models.kinds.MODEL_KINDS: "pretrain", or the Task.model_kind of a task
    terms: tuple[str, ...]
    best_metric: str
    step: Callable[[nn.Module, dict], dict[str, Tensor]]
    validate: Callable[[Any, Batches, torch.device], tuple[Tensor, Tensor]]
    metrics: tuple[str, ...] = ()  # the validation metrics after the losses (none for pre-training)
    finish: Callable[[Tensor, Tensor], list[float]] | None = None  # summed metrics and their counts -> means
    # the epoch line's validation part: groups of metrics (joined by " · "), none: the validation loss
    line: tuple[tuple[str, ...], ...] = ()

    def metric_names(self) -> list[str]:
        """The validation metrics the phase reports: val_loss, val_<term> per loss term, then the kind's metrics."""
        return ["val_loss", *(f"val_{t}" for t in self.terms), *self.metrics]

    def describe(self, val: dict[str, float]) -> str:
        """The validation metrics in one line: the groups of ``line``, else the validation loss."""
        if not self.line:
            return f"val loss {val['val_loss']:.4f}"
        return "val " + " · ".join(" ".join(f"{name} {val[name]:.3f}" for name in group) for group in self.line)


def loss_sums(step_out: dict[str, Tensor], terms: tuple[str, ...], batch_size: int) -> Tensor:
    """(loss, terms...) of one step's output, as float64 sums over the batch's `batch_size` scenarios."""
    return torch.stack([step_out["loss"].detach().double().cpu(),
                        *(step_out[t].double().cpu() for t in terms)]) * batch_size
