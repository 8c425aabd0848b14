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

from fmae_eval.models import encoder_inference, scene
from fmae_eval.models.agent_embedding import AgentEmbedding
from fmae_eval.models.config import EncoderConfig, ForecastConfig
from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, XY
from fmae_eval.models.constants import (
    FOCAL_AGENT,
    HISTORY_TOKEN_CHANNELS,
    LANE_TOKEN_CHANNELS,
    NUM_AGENT_TYPES,
)
from fmae_eval.models.layers import (
    LaneEmbedding,
    MultimodalDecoder,
    TransformerBlock,
    dense_predictor,
    drop_path_rates,
    init_weights,
    position_embedding,
)
from fmae_eval.models.inference import use_fast_path

TYPE_EMBED_STD = 0.02  # initial std of the learned type embeddings and mask tokens


def encoder_blocks(config: EncoderConfig, depth: int) -> nn.ModuleList:
    rates = drop_path_rates(config.drop_path, depth)
    return nn.ModuleList(
        TransformerBlock(config.embed_dim, config.num_heads, config.mlp_ratio, rates[i]) for i in range(depth)
    )


class ForecastModel(nn.Module):
    """forward(batch) -> {"y_hat": (B, 6, 60, 2), "pi": (B, 6) logits, "y_hat_others": (B, N-1, 60, 2)}.

    ``y_hat`` is in the scenario's local frame (the focal agent's current
    position is the origin); ``y_hat_others`` are relative to each agent's own
    current position. Padded agents and lanes never affect real ones.

    In eval mode without autograd the same outputs come from a faster,
    equivalent computation (``encoder_inference``) that skips padded agents
    and lanes; there the rows of ``y_hat_others`` of padded agents (which the
    reference fills with forecasts of nothing) are 0. ``forecast_focal`` gives
    ``y_hat`` and ``pi`` alone, which is less work still.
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

    def encode(self, batch: scene.Batch) -> tuple[Tensor, Tensor]:
        """Encoded tokens (B, N + M, dim), agents first, and their key padding mask (B, N + M)."""
        dim = self.config.encoder.embed_dim
        agents = scene.agent_valid(batch)
        lanes = scene.lane_valid(batch)
        agent_tokens = scene.embed_rows(self.hist_embed, scene.history_features(batch), agents, dim)
        lane_tokens = scene.embed_rows(self.lane_embed, scene.lane_features(batch), lanes, dim)
        agent_tokens = agent_tokens + self.actor_type_embed[scene.agent_types(batch)]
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
        if self._fast_path_applies(batch):
            return self._forward_fast(batch, focal_only=False)
        tokens, _ = self.encode(batch)
        num_agents = scene.agent_valid(batch).shape[1]
        return self.decode(tokens, num_agents)

    def forecast_focal(self, batch: scene.Batch) -> dict[str, Tensor]:
        """{"y_hat", "pi"} of the focal agents only (as ``forward``); for inference."""
        if self._fast_path_applies(batch):
            return self._forward_fast(batch, focal_only=True)
        out = self.forward(batch)
        return {"y_hat": out["y_hat"], "pi": out["pi"]}

    def _fast_path_applies(self, batch: scene.Batch) -> bool:
        return (
            use_fast_path(self)
            and all(encoder_inference.supports_fast_path(block) for block in self.blocks)
            and bool(scene.agent_valid(batch)[:, FOCAL_AGENT].all())
        )

    def _forward_fast(self, batch: scene.Batch, focal_only: bool) -> dict[str, Tensor]:
        """``forward`` over real tokens only (eval mode, no autograd); see ``encoder_inference``.

        The last block computes outputs only for the tokens the heads read: the
        focal agents (``focal_only``) or all real agents.
        """
        dim = self.config.encoder.embed_dim
        agents, lanes = scene.agent_valid(batch), scene.lane_valid(batch)
        batch_size, num_agents = agents.shape
        valid = torch.cat([agents, lanes], dim=1)
        layout = encoder_inference.pack(valid)
        packed_index = torch.full(valid.shape, -1, dtype=torch.long, device=valid.device)
        packed_index[valid] = torch.arange(layout.rank.shape[0], device=valid.device)
        agent_rows, lane_rows = packed_index[:, :num_agents][agents], packed_index[:, num_agents:][lanes]

        agent_tokens = self.hist_embed(scene.history_features(batch)[agents])
        agent_tokens = agent_tokens + self.actor_type_embed[scene.agent_types(batch)[agents]]
        lane_tokens = self.lane_embed(scene.lane_features(batch)[lanes]) + self.lane_type_embed[0]
        tokens = agent_tokens.new_empty(layout.rank.shape[0], dim)
        tokens.index_copy_(0, agent_rows, agent_tokens)
        tokens.index_copy_(0, lane_rows, lane_tokens)
        positions = torch.cat([scene.agent_position_features(batch), scene.lane_position_features(batch)], dim=1)
        tokens = tokens + self.pos_embed(positions[valid])

        # agents come first in each scenario, so their ranks are those of a prefix of its tokens
        queries = packed_index[:, FOCAL_AGENT] if focal_only else agent_rows
        query_width = 1 if focal_only else int(agents.sum(dim=1).max())
        query_layout = encoder_inference.PackedLayout(
            batch_size, query_width, layout.scenario[queries], layout.rank[queries], layout.key_mask
        )
        for block in self.blocks[:-1]:
            tokens = encoder_inference.block_fast(block, tokens, layout)
        tokens = encoder_inference.block_fast(self.blocks[-1], tokens, layout, queries, query_layout)
        tokens = self.norm(tokens)  # (queries, dim), in the order of ``queries``

        if focal_only:
            y_hat, pi = self.decoder(tokens)
            return {"y_hat": y_hat, "pi": pi}
        agent_index = torch.arange(num_agents, device=valid.device).expand(batch_size, num_agents)[agents]
        focal = agent_index == FOCAL_AGENT
        y_hat, pi = self.decoder(tokens[focal])
        others = tokens.new_zeros(batch_size * max(0, num_agents - 1), AV2_FUTURE_NUM_TIMESTEPS * XY)
        if num_agents > 1:
            scenario = layout.scenario[queries][~focal]
            others.index_copy_(0, scenario * (num_agents - 1) + agent_index[~focal] - 1,
                               self.dense_predictor(tokens[~focal]))
        return {"y_hat": y_hat, "pi": pi, "y_hat_others": others.view(batch_size, -1, AV2_FUTURE_NUM_TIMESTEPS, XY)}
