"""The single-agent task's model kind: the fine-tuned forecasting model, the focal track's modes."""

from __future__ import annotations

import torch
from torch import nn

from fmae_eval.models import sizes
from fmae_eval.models.config import ForecastConfig
from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.fast.fast_forecast import fast_forecaster
from fmae_eval.models.kinds.base import Forecaster, ModelKind, SceneForecast
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.forecast import ForecastModel


def focal_forecaster(model: nn.Module) -> Forecaster:
    """The focal track's modes, one slot per scene (``fast_forecaster``)."""
    if not isinstance(model, ForecastModel):
        raise TypeError(f"a forecast model is a ForecastModel, got {type(model).__name__}")
    fast = fast_forecaster(model)

    def forecast(batch: scene.Batch) -> SceneForecast:
        out = fast.forecast_focal(batch)  # y_hat (B, K, 60, 2), in the frame centred on the focal track
        y_hat = out["y_hat"].double().unsqueeze(2)
        agents = torch.full((y_hat.shape[0], 1), FOCAL_AGENT, dtype=torch.long, device=y_hat.device)
        return SceneForecast(y_hat, out["pi"], agents)

    return forecast


KIND = ModelKind("forecast", ForecastConfig, ForecastModel, markers=("decoder", "dense_predictor"),
                 sized=sizes.forecast_config, for_encoder=sizes.forecast_config_for_encoder,
                 forecaster=focal_forecaster)
