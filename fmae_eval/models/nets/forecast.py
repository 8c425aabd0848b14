"""The Forecast-MAE forecasting model (the fine-tuned model of the paper).

Agent histories (neighbourhood-attention pyramid) and lane segments
(mini-PointNet) become one token each; a position embedding and a learned type
embedding are added; a pre-norm Transformer encoder mixes all tokens of a
scenario; a multimodal head forecasts the focal agent and a dense head every
other agent.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, XY
from fmae_eval.models.config import EncoderConfig, ForecastConfig
from fmae_eval.models.constants import (
    FOCAL_AGENT,
    HISTORY_TOKEN_CHANNELS,
    LANE_TOKEN_CHANNELS,
    NUM_AGENT_TYPES,
)
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.agent_embedding import AgentEmbedding
from fmae_eval.models.nets.layers import (
    LaneEmbedding,
    MultimodalDecoder,
    TransformerBlock,
    dense_predictor,
    drop_path_rates,
    init_weights,
    position_embedding,
)

TYPE_EMBED_STD = 0.02  # initial std of the learned type embeddings and mask tokens


def encoder_blocks(config: EncoderConfig, depth: int) -> nn.ModuleList:
    """`depth` TransformerBlocks of the encoder's width, drop-path rates rising to `config.drop_path`."""
    rates = drop_path_rates(config.drop_path, depth)
    return nn.ModuleList(
        TransformerBlock(config.embed_dim, config.num_heads, config.mlp_ratio, rates[i]) for i in range(depth)
    )


class ForecastModel(nn.Module):
    """forward(batch) -> {"y_hat": (B, 6, 60, 2), "pi": (B, 6) logits, "y_hat_others": (B, N-1, 60, 2)}.

    ``y_hat`` is in the scenario's local frame (the focal agent's current
    position is the origin); ``y_hat_others`` are relative to each agent's own
    current position. Padded agents and lanes never affect real ones.

    This is the reference computation, for training and evaluation; inference
    asks for the faster, equivalent one explicitly:
    ``fmae_eval.models.fast.fast_forecaster(model)``, and training with
    ``fmae_eval.models.fast.training_forward(model)`` (padded agents' rows of
    ``y_hat_others`` are 0 there).
    """

    def __init__(self, config: ForecastConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or ForecastConfig()
        enc = config.encoder
        dim = enc.embed_dim
        self.hist_embed = AgentEmbedding(HISTORY_TOKEN_CHANNELS, dim, enc.agent_embedding, enc.drop_path)
        self.lane_embed = LaneEmbedding(LANE_TOKEN_CHANNELS, dim, enc.lane_embedding.hidden_dims)
        self.pos_embed = position_embedding(dim)
        self.blocks = encoder_blocks(enc, enc.depth)
        self.norm = nn.LayerNorm(dim)
        self.actor_type_embed = nn.Parameter(torch.empty(NUM_AGENT_TYPES, dim))
        self.lane_type_embed = nn.Parameter(torch.empty(1, 1, dim))
        self.decoder = MultimodalDecoder(dim, config.num_modes, AV2_FUTURE_NUM_TIMESTEPS, config.head_hidden_dim)
        self.dense_predictor = dense_predictor(dim, config.head_hidden_dim, AV2_FUTURE_NUM_TIMESTEPS)
        nn.init.normal_(self.actor_type_embed, std=TYPE_EMBED_STD)
        nn.init.normal_(self.lane_type_embed, std=TYPE_EMBED_STD)
        self.apply(init_weights)

    def lane_bn_over_all_slots(self) -> bool:
        """In training, the lane BatchNorm's statistics include the padded lane slots (the paper's code)
        unless ``bn_real_lanes_only``; in eval mode only real lanes are embedded (running statistics)."""
        return self.training and not self.config.encoder.bn_real_lanes_only

    def encode(self, batch: scene.Batch) -> tuple[Tensor, Tensor]:
        """Encoded tokens (B, N + M, dim), agents first, and their key padding mask (B, N + M)."""
        dim = self.config.encoder.embed_dim
        agents = scene.agent_valid(batch)
        lanes = scene.lane_valid(batch)
        agent_tokens = scene.embed_rows(self.hist_embed, scene.history_features(batch), agents, dim)
        lane_tokens = scene.embed_lanes(self.lane_embed, batch, dim, self.lane_bn_over_all_slots())
        agent_tokens = agent_tokens + scene.type_rows(self.actor_type_embed, scene.agent_types(batch))
        lane_tokens = lane_tokens + self.lane_type_embed
        tokens = torch.cat([agent_tokens, lane_tokens], dim=1)
        positions = torch.cat([scene.agent_position_features(batch), scene.lane_position_features(batch)], dim=1)
        tokens = tokens + self.pos_embed(positions)
        key_padding_mask = torch.cat([~agents, ~lanes], dim=1)
        for block in self.blocks:
            tokens = block(tokens, key_padding_mask)
        return self.norm(tokens), key_padding_mask

    def decode(self, tokens: Tensor, num_agents: int) -> dict[str, Tensor]:
        """Heads over encoded tokens; ``num_agents`` = N, the padded agent count."""
        y_hat, pi = self.decoder(tokens[:, FOCAL_AGENT])
        others = self.dense_predictor(tokens[:, FOCAL_AGENT + 1 : num_agents])
        y_hat_others = others.view(tokens.shape[0], -1, AV2_FUTURE_NUM_TIMESTEPS, XY)
        return {"y_hat": y_hat, "pi": pi, "y_hat_others": y_hat_others}

    def forward(self, batch: scene.Batch) -> dict[str, Tensor]:
        """{"y_hat": (B, 6, 60, 2), "pi": (B, 6), "y_hat_others": (B, N-1, 60, 2)}; see the class docstring."""
        tokens, _ = self.encode(batch)
        num_agents = scene.agent_valid(batch).shape[1]
        return self.decode(tokens, num_agents)
