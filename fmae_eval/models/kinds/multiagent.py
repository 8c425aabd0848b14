"""The multi-agent task's model kind: the paper code's multi-agent baseline, a joint head over every
scored track; ``joint_forecaster`` is the inference of every joint head (the WOMD kind's too)."""

from __future__ import annotations

import torch
from torch import nn

from fmae_eval.models import sizes
from fmae_eval.models.config import MultiAgentConfig
from fmae_eval.models.fast.fast_multiagent import fast_multiagent
from fmae_eval.models.kinds.base import Forecaster, ModelKind, SceneForecast
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.multiagent import MultiAgentModel, scored_agents


def joint_forecaster(model: nn.Module) -> Forecaster:
    """Every scored agent's trajectory in each joint world (``fast_multiagent``), one slot per agent."""
    if not isinstance(model, MultiAgentModel):
        raise TypeError(f"a multiagent model is a MultiAgentModel, got {type(model).__name__}")
    fast = fast_multiagent(model)

    def forecast(batch: scene.Batch) -> SceneForecast:
        scored = scored_agents(batch)
        out = fast.forecast(batch, scored)  # the scored agents' trajectories only, each from its own position
        centres = scene.tensor(batch, "x_centers").double()  # each agent's current position, local frame
        y_hat = out["y_hat"].double() + centres[:, None, :, None, :]  # (B, K, N, T, 2)
        slots = torch.arange(scored.shape[1], device=scored.device).expand_as(scored)
        return SceneForecast(y_hat, out["pi"], torch.where(scored, slots, -1))

    return forecast


KIND = ModelKind("multiagent", MultiAgentConfig, MultiAgentModel,
                 markers=("traj_decoder", "prob_decoder", "one_hot_mask"),
                 sized=sizes.multiagent_config, for_encoder=sizes.multiagent_config_for_encoder,
                 forecaster=joint_forecaster, leaves_out_unfeaturisable=True)
