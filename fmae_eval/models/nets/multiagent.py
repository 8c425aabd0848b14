"""The multi-agent forecasting model: every scored agent's joint modes from the Forecast-MAE encoder.

The paper code's multi-agent baseline (``src/model/multiagent/model_forecast_ma.py`` of
jchengai/forecast-mae, conf ``model_forecast_multiagent.yaml``), on the encoder of
``ForecastModel`` (the same modules under the same names, so a pre-trained encoder loads into
either). Its head:

- a joint mode ("world") k is a one-hot vector e_k of ``num_modes``;
- agent i's trajectory in world k: ``traj_decoder([token_i, e_k])``, an MLP
  (dim + K -> head_hidden_dim -> dim -> 60 x 2), relative to the agent's own current position,
  in the scene's local frame;
- world k's logit: ``prob_decoder([scene, e_k])``, an MLP of the same shape (dim + K ->
  head_hidden_dim -> dim -> 1) over the mean of every real token (agents and lanes) after the
  encoder, so one probability per joint mode. It must be non-linear: a linear layer's scene term
  is the same for every world, so the softmax over the worlds would never depend on the scene.

``forward(batch)`` -> ``{"y_hat": (B, K, N, 60, 2), "pi": (B, K) logits}``; padded agents get
trajectories too (ignored everywhere). Which agents are scored is ``scored_agents(batch)``:
real agents whose object category (``x_attr[..., 1]``) is 2 or 3.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fmae_eval.constants import AV2_SCORED_CATEGORY_MIN, XY
from fmae_eval.models.config import MultiAgentConfig
from fmae_eval.models.constants import (
    HISTORY_TOKEN_CHANNELS,
    LANE_TOKEN_CHANNELS,
    NUM_AGENT_TYPES,
)
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.agent_embedding import AgentEmbedding
from fmae_eval.models.nets.forecast import TYPE_EMBED_STD, ForecastModel, encoder_blocks
from fmae_eval.models.nets.layers import LaneEmbedding, init_weights, position_embedding

AGENT_ATTR_CATEGORY = 1  # column of x_attr holding the object category


def scored_agents(batch: scene.Batch) -> Tensor:
    """(B, N) True for the real agents the multi-agent task forecasts and scores (category 2, 3)."""
    category = scene.tensor(batch, "x_attr")[..., AGENT_ATTR_CATEGORY]
    return (category >= AV2_SCORED_CATEGORY_MIN) & scene.agent_valid(batch)


class HeadMLP(nn.Module):
    """``mlp``: Linear(in, hidden) -> ReLU -> Linear(hidden, dim) -> ReLU -> Linear(dim, out) (the
    paper code's MLPDecoder, whose tensor names ``mlp.0``, ``mlp.2``, ``mlp.4`` this keeps)."""

    def __init__(self, in_dim: int, hidden_dim: int, dim: int, out_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, dim), nn.ReLU(),
                                 nn.Linear(dim, out_dim))

    def forward(self, x: Tensor) -> Tensor:
        """x: (..., in_dim) -> (..., out_dim)."""
        return self.mlp(x)


class MultiAgentModel(nn.Module):
    """forward(batch) -> {"y_hat": (B, K, N, 60, 2), "pi": (B, K) logits}; see the module docstring."""

    one_hot_mask: Tensor  # (K, K) identity, a buffer

    def __init__(self, config: MultiAgentConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or MultiAgentConfig()
        enc = config.encoder
        dim, modes = enc.embed_dim, config.num_modes
        self.hist_embed = AgentEmbedding(HISTORY_TOKEN_CHANNELS, dim, enc.agent_embedding, enc.drop_path)
        self.lane_embed = LaneEmbedding(LANE_TOKEN_CHANNELS, dim, enc.lane_embedding.hidden_dims)
        self.pos_embed = position_embedding(dim)
        self.blocks = encoder_blocks(enc, enc.depth)
        self.norm = nn.LayerNorm(dim)
        self.actor_type_embed = nn.Parameter(torch.empty(NUM_AGENT_TYPES, dim))
        self.lane_type_embed = nn.Parameter(torch.empty(1, 1, dim))
        self.traj_decoder: HeadMLP = HeadMLP(dim + modes, config.head_hidden_dim, dim, config.future_steps * XY)
        self.prob_decoder: HeadMLP = HeadMLP(dim + modes, config.head_hidden_dim, dim, 1)
        self.register_buffer("one_hot_mask", torch.eye(modes))  # in the state dict, as in the paper's
        nn.init.normal_(self.actor_type_embed, std=TYPE_EMBED_STD)
        nn.init.normal_(self.lane_type_embed, std=TYPE_EMBED_STD)
        self.apply(init_weights)

    # the encoder is ForecastModel's, module for module
    lane_bn_over_all_slots = ForecastModel.lane_bn_over_all_slots
    encode = ForecastModel.encode

    def decode(self, tokens: Tensor, key_padding_mask: Tensor, num_agents: int) -> dict[str, Tensor]:
        """Joint head over encoded tokens (B, N + M, dim); ``num_agents`` = N, the padded agent count."""
        batch, modes = tokens.shape[0], self.config.num_modes
        valid = (~key_padding_mask).to(tokens.dtype).unsqueeze(-1)
        pooled = (tokens * valid).sum(dim=1) / valid.sum(dim=1).clamp_min(1.0)  # mean of the real tokens
        one_hot = self.one_hot_mask.to(tokens.dtype)
        agents = tokens[:, :num_agents].unsqueeze(1).expand(-1, modes, -1, -1)  # (B, K, N, dim)
        agents = torch.cat([agents, one_hot.view(1, modes, 1, modes).expand(batch, -1, num_agents, -1)], dim=-1)
        worlds = torch.cat([pooled.unsqueeze(1).expand(-1, modes, -1), one_hot.unsqueeze(0).expand(batch, -1, -1)],
                           dim=-1)
        y_hat = self.traj_decoder(agents).view(batch, modes, num_agents, self.config.future_steps, XY)
        return {"y_hat": y_hat, "pi": self.prob_decoder(worlds).squeeze(-1)}

    def forward(self, batch: scene.Batch) -> dict[str, Tensor]:
        """{"y_hat": (B, K, N, 60, 2), "pi": (B, K) logits}: K joint worlds of all N agents."""
        # ForecastModel.encode reads only the modules both models have
        tokens, key_padding_mask = self.encode(batch)  # type: ignore[misc]
        return self.decode(tokens, key_padding_mask, scene.agent_valid(batch).shape[1])
