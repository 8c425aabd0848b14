"""What differs between pre-training and forecasting: the step's losses, validation and its line.

One Phase per model kind (``PHASES``): the training half of a kind, the part
``fmae_eval/models/kinds.py`` (which the models' layer holds) cannot. A phase knows
nothing of optimisers, checkpoints or processes; ``engine.py`` runs any phase the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

import torch
from torch import Tensor, nn

from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS
from fmae_eval.models.config import ModelConfig
from fmae_eval.models.kinds import kind_of_config
from trainers import multiagent, womd
from trainers.losses import LOSS_TERMS, forecast_loss
from trainers.metrics import MetricSums

PRETRAIN_TERMS = ("future_loss", "history_loss", "lane_loss")
VAL_MASK_SEED = 20230607  # pre-training validation hides the same tokens every epoch

Batches = Iterable[dict[str, Any]]  # collated batches, as ``collate`` returns them


@dataclass(frozen=True)
class Phase:
    """``step(model, batch)`` -> {"loss", *terms}; ``validate`` -> metrics; ``best_metric`` is minimised.

    ``step`` calls whatever it is given as the model's forward (``engine.train_one_epoch``: the model or
    its fast training path, ``fmae_eval.models.fast.training_forward``); ``validate`` the eval-mode model.
    """

    kind: str  # a key of fmae_eval.models.kinds.MODEL_KINDS: "pretrain", or the Task.model_kind of a task
    terms: tuple[str, ...]
    best_metric: str
    step: Callable[[nn.Module, dict], dict[str, Tensor]]
    validate: Callable[[nn.Module, Batches, torch.device], tuple[Tensor, Tensor]]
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


def _forecast_step(model: nn.Module, batch: dict) -> dict[str, Tensor]:
    return forecast_loss(model(batch), batch)


def _pretrain_step(model: nn.Module, batch: dict) -> dict[str, Tensor]:
    out = model(batch)
    return {"loss": out["loss"], **{t: out[t] for t in PRETRAIN_TERMS}}


def _loss_sums(step_out: dict[str, Tensor], terms: tuple[str, ...], batch_size: int) -> Tensor:
    return torch.stack([step_out["loss"].detach().double().cpu(),
                        *(step_out[t].double().cpu() for t in terms)]) * batch_size


def _validate_forecast(model: nn.Module, batches: Batches, device: torch.device) -> tuple[Tensor, Tensor]:
    """Sums (val_loss, terms..., metrics...) over this rank's scenarios; counts (scenarios, scored scenarios)."""
    losses = torch.zeros(1 + len(LOSS_TERMS), dtype=torch.float64)
    metrics = MetricSums.zeros()
    count = torch.zeros((), dtype=torch.float64)
    for batch in batches:
        out = model(batch)
        size = len(batch["scenario_id"])
        losses += _loss_sums(forecast_loss(out, batch), LOSS_TERMS, size)
        count += size
        metrics.add_forecast(out, batch)
    return torch.cat([losses, metrics.sums]), torch.stack([count, metrics.count])


def _validate_pretrain(model: nn.Module, batches: Batches, device: torch.device) -> tuple[Tensor, Tensor]:
    generator = torch.Generator(device=device).manual_seed(VAL_MASK_SEED)
    losses = torch.zeros(1 + len(PRETRAIN_TERMS), dtype=torch.float64)
    count = torch.zeros((), dtype=torch.float64)
    for batch in batches:
        out = model(batch, generator=generator)
        size = len(batch["scenario_id"])
        losses += _loss_sums(out, PRETRAIN_TERMS, size)
        count += size
    return losses, count.view(1)


def finish_validation(phase: Phase, sums: Tensor, counts: Tensor) -> dict[str, float]:
    """Summed (over ranks) validation values -> means, named as ``phase.metric_names()``."""
    num_losses = 1 + len(phase.terms)
    n = max(float(counts[0]), 1.0)
    values = [float(v) / n for v in sums[:num_losses]]
    if phase.finish is not None:
        values += phase.finish(sums[num_losses:], counts[1:])
    return dict(zip(phase.metric_names(), values))


def _finish_forecast(sums: Tensor, counts: Tensor) -> list[float]:
    """The displacement metrics' means over the scored scenarios (counts[0])."""
    m = max(float(counts[0]), 1.0)
    return [float(v) / m for v in sums]


FORECAST = Phase("forecast", LOSS_TERMS, "minFDE6", _forecast_step, _validate_forecast,
                 DISPLACEMENT_METRIC_COLUMNS, _finish_forecast,
                 line=(("minADE6", "minFDE6", "MR6"), ("minADE1", "minFDE1", "MR1")))
PRETRAIN = Phase("pretrain", PRETRAIN_TERMS, "val_loss", _pretrain_step, _validate_pretrain)
MULTIAGENT = Phase("multiagent", multiagent.MULTIAGENT_LOSS_TERMS, multiagent.BEST_METRIC, multiagent.multiagent_step,
                   multiagent.validate_multiagent, multiagent.MULTIAGENT_METRIC_COLUMNS, multiagent.finish,
                   line=(("AvgMinADE6", "AvgMinFDE6", "ActorMR6"),))

WOMD = Phase("womd", multiagent.MULTIAGENT_LOSS_TERMS, womd.BEST_METRIC, multiagent.multiagent_step, womd.validate_womd,
             womd.WOMD_METRIC_COLUMNS, womd.finish, line=(womd.WOMD_METRIC_COLUMNS,))

PHASES: dict[str, Phase] = {p.kind: p for p in (FORECAST, PRETRAIN, MULTIAGENT, WOMD)}
"""Model kind -> its Phase: one per kind of fmae_eval.models.kinds.MODEL_KINDS (tests/test_tasks.py checks)."""


def phase_for(kind: str) -> Phase:
    """The Phase of model kind `kind`; raises ValueError for a kind without one."""
    if kind not in PHASES:
        raise ValueError(f"no training phase for model kind {kind!r}; expected one of {', '.join(PHASES)}")
    return PHASES[kind]


def build_model(config: ModelConfig) -> nn.Module:
    """A new, randomly initialised model for `config` (the network of its kind)."""
    return kind_of_config(config).model_class(config)
