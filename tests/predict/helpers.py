"""Helpers of the predict tests."""

from __future__ import annotations

from pathlib import Path

import torch

from fmae_eval.features import FEATURE_VERSION
from fmae_eval.models import ForecastModel, save_checkpoint
from tests.models.helpers import TINY_FORECAST


def tiny_forecast_checkpoint(path: Path, seed: int = 0) -> Path:
    """A tiny forecasting model's checkpoint (random weights of `seed`)."""
    torch.manual_seed(seed)
    return save_checkpoint(path, ForecastModel(TINY_FORECAST), "forecast", TINY_FORECAST, FEATURE_VERSION)
