"""The single-agent forecasting model's Phase: the paper's forecast loss, the displacement metrics."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS
from trainers.losses import LOSS_TERMS, forecast_loss
from trainers.metrics import MetricSums
from trainers.phases.base import Batches, Phase, loss_sums


def _forecast_step(model: nn.Module, batch: dict) -> dict[str, Tensor]:
    return forecast_loss(model(batch), batch)


def _validate_forecast(model: Callable[[dict], dict[str, Tensor]], batches: Batches,
                       device: torch.device) -> tuple[Tensor, Tensor]:
    """Sums (val_loss, terms..., metrics...) over this rank's scenarios; counts (scenarios, scored scenarios).
    `model`: the eval-mode model's forward (its fast eval path in training: the same outputs up to rounding)."""
    losses = torch.zeros(1 + len(LOSS_TERMS), dtype=torch.float64)
    metrics = MetricSums.zeros()
    count = torch.zeros((), dtype=torch.float64)
    for batch in batches:
        out = model(batch)
        size = len(batch["scenario_id"])
        losses += loss_sums(forecast_loss(out, batch), LOSS_TERMS, size)
        count += size
        metrics.add_forecast(out, batch)
    return torch.cat([losses, metrics.sums]), torch.stack([count, metrics.count])


def _finish_forecast(sums: Tensor, counts: Tensor) -> list[float]:
    """The displacement metrics' means over the scored scenarios (counts[0])."""
    m = max(float(counts[0]), 1.0)
    return [float(v) / m for v in sums]


PHASE = Phase("forecast", LOSS_TERMS, "minFDE6", _forecast_step, _validate_forecast,
              DISPLACEMENT_METRIC_COLUMNS, _finish_forecast,
              line=(("minADE6", "minFDE6", "MR6"), ("minADE1", "minFDE1", "MR1")))
