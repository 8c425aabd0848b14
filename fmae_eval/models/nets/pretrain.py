"""The Forecast-MAE pre-training model: a masked autoencoder over agents and lanes.

Each real agent has a history token and, when it has a valid future, a future
token; each lane segment has a lane token. A complementary random mask (see
``masking.py``) picks the visible tokens; only those go through the encoder.
(In the paper's code the encoder also attends to the zero-filled padded slots of
each group, with a +1 score bonus: ``PretrainConfig.mae_exclude_padding``.)
The asymmetric decoder sees every token: encoded ones (after a linear
projection) and learned mask tokens for the hidden ones, each with a decoder
position embedding. Linear heads reconstruct hidden histories (50 x 2, relative
to the current position), futures (60 x 2) and lane polylines (20 x 2, relative
to the lane center). Losses: L1, L1 and MSE over observed steps/points of
hidden tokens, weighted by ``loss_weights`` (future, history, lane); the masking
strategy (``PretrainConfig.masking``, default the paper's complementary one) picks
which tokens are hidden and which terms train, and whether the futures are tokens at
all (``SceneMask.future_tokens``: the rows of the paper's ablation without the future
as an input have no future token in the encoder or the decoder).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fmae_eval.constants import (
    CENTERLINE_NUM_POINTS,
    XY,
)
from fmae_eval.models.config import PretrainConfig
from fmae_eval.models.constants import (
    FUTURE_TOKEN_CHANNELS,
    HISTORY_TOKEN_CHANNELS,
    LANE_TOKEN_CHANNELS,
    NUM_AGENT_TYPES,
)
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.agent_embedding import AgentEmbedding
from fmae_eval.models.nets.forecast import TYPE_EMBED_STD, encoder_blocks
from fmae_eval.models.nets.layers import LaneEmbedding, init_weights, position_embedding
from fmae_eval.models.nets.masking import (
    SceneMask,
    pack_visible,
    pack_visible_by_group,
    sample_strategy_mask,
    unpack_into,
)


def masked_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean absolute error over the (…, 2) points where ``mask`` (…) is True; 0 if none."""
    weight = mask.unsqueeze(-1).to(pred.dtype)
    return ((pred - target).abs() * weight).sum() / (weight.sum() * pred.shape[-1]).clamp_min(1.0)


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean squared error over the (…, 2) points where ``mask`` (…) is True; 0 if none."""
    weight = mask.unsqueeze(-1).to(pred.dtype)
    return ((pred - target).square() * weight).sum() / (weight.sum() * pred.shape[-1]).clamp_min(1.0)


def _check_mask(mask: SceneMask, agents: Tensor, with_future: Tensor, lanes: Tensor) -> None:
    """A given mask must fit the batch and show only tokens that exist."""
    pairs = [(mask.history_visible, agents), (mask.future_visible, with_future), (mask.lane_visible, lanes)]
    if mask.future_tokens is not None:  # the futures that are tokens: valid ones, and only those shown
        pairs.append((mask.future_tokens, with_future))
    for visible, exists in pairs:
        if visible.shape != exists.shape or visible.dtype != torch.bool:
            raise ValueError(f"mask of shape {tuple(visible.shape)} does not fit the batch's {tuple(exists.shape)}")
        if bool((visible & ~exists).any()):
            raise ValueError("the mask shows a padded agent or lane, or the future of an agent without one")
    if bool((mask.future_visible & ~mask.futures(with_future)).any()):
        raise ValueError("the mask shows a future that is not a token (SceneMask.future_tokens)")


class PretrainModel(nn.Module):
    """forward(batch, mask=None, generator=None) -> losses, reconstructions and the mask used.

    Returns ``loss`` (weighted sum, with grad), detached ``future_loss``,
    ``history_loss``, ``lane_loss``, reconstructions ``x_hat`` (B, N, 50, 2),
    ``y_hat`` (B, N, 60, 2), ``lane_hat`` (B, M, 20, 2), and the bool masks
    ``history_visible``, ``future_visible`` (B, N), ``lane_visible`` (B, M).
    A mask is drawn with ``generator`` (or the global RNG) unless given.
    """

    def __init__(self, config: PretrainConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or PretrainConfig()
        enc = config.encoder
        dim = enc.embed_dim
        self.hist_embed = AgentEmbedding(HISTORY_TOKEN_CHANNELS, dim, enc.agent_embedding, enc.drop_path)
        self.future_embed = AgentEmbedding(FUTURE_TOKEN_CHANNELS, dim, enc.agent_embedding, enc.drop_path)
        self.lane_embed = LaneEmbedding(LANE_TOKEN_CHANNELS, dim, enc.lane_embedding.hidden_dims)
        self.pos_embed = position_embedding(dim)
        self.blocks = encoder_blocks(enc, enc.depth)
        self.norm = nn.LayerNorm(dim)

        self.decoder_embed = nn.Linear(dim, dim)
        self.decoder_pos_embed = position_embedding(dim)
        self.decoder_blocks = encoder_blocks(enc, config.decoder_depth)
        self.decoder_norm = nn.LayerNorm(dim)

        self.actor_type_embed = nn.Parameter(torch.empty(NUM_AGENT_TYPES, dim))
        self.lane_type_embed = nn.Parameter(torch.empty(1, 1, dim))
        self.lane_mask_token = nn.Parameter(torch.empty(1, 1, dim))
        self.future_mask_token = nn.Parameter(torch.empty(1, 1, dim))
        self.history_mask_token = nn.Parameter(torch.empty(1, 1, dim))

        self.future_pred = nn.Linear(dim, config.future_steps * XY)
        self.history_pred = nn.Linear(dim, config.history_steps * XY)
        self.lane_pred = nn.Linear(dim, CENTERLINE_NUM_POINTS * XY)

        for token in (
            self.actor_type_embed,
            self.lane_type_embed,
            self.lane_mask_token,
            self.future_mask_token,
            self.history_mask_token,
        ):
            nn.init.normal_(token, std=TYPE_EMBED_STD)
        self.apply(init_weights)

    def sample_mask(self, batch: scene.Batch, generator: torch.Generator | None = None) -> SceneMask:
        """A mask of the configured strategy and ratios for `batch`, drawn with `generator` (or the global RNG)."""
        return sample_strategy_mask(
            self.config.masking,
            scene.agent_valid(batch),
            scene.has_future(batch),
            scene.lane_valid(batch),
            self.config.history_mask_ratio,
            self.config.lane_mask_ratio,
            generator,
        )

    def mask_for(
        self, batch: scene.Batch, mask: SceneMask | None = None, generator: torch.Generator | None = None
    ) -> SceneMask:
        """The mask ``forward`` uses: ``mask``, checked against the batch, or one drawn with ``generator``."""
        if mask is None:
            return self.sample_mask(batch, generator)
        _check_mask(mask, scene.agent_valid(batch), scene.has_future(batch), scene.lane_valid(batch))
        return mask

    def embed_tokens(self, batch: scene.Batch, with_future: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """All tokens (B, 2N + M, dim) [histories, futures, lanes] and their position features; the futures
        embedded are ``with_future`` (B, N) (default: every valid one), the others' slots are zero."""
        dim = self.config.encoder.embed_dim
        agents = scene.agent_valid(batch)
        hist = scene.embed_rows(self.hist_embed, scene.history_features(batch), agents, dim)
        with_future = scene.has_future(batch) if with_future is None else with_future
        fut = scene.embed_rows(self.future_embed, scene.future_features(batch), with_future, dim)
        all_slots = self.training and not self.config.encoder.bn_real_lanes_only  # see ForecastModel
        lanes = scene.embed_lanes(self.lane_embed, batch, dim, all_slots)
        types = scene.type_rows(self.actor_type_embed, scene.agent_types(batch))
        tokens = torch.cat([hist + types, fut + types, lanes + self.lane_type_embed], dim=1)
        agent_pos = scene.agent_position_features(batch)
        positions = torch.cat([agent_pos, agent_pos, scene.lane_position_features(batch)], dim=1)
        return tokens + self.pos_embed(positions), positions

    def forward(
        self,
        batch: scene.Batch,
        mask: SceneMask | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Losses, reconstructions and masks (see the class docstring); `mask` is checked if given, else drawn."""
        agents = scene.agent_valid(batch)
        lanes = scene.lane_valid(batch)
        num_agents, num_lanes = agents.shape[1], lanes.shape[1]
        mask = self.mask_for(batch, mask, generator)
        with_future = mask.futures(scene.has_future(batch))

        tokens, positions = self.embed_tokens(batch, with_future)
        if self.config.mae_exclude_padding:
            layout = pack_visible(tokens, mask.token_visible())
            encoder_padding = layout.key_padding_mask
        else:  # the paper's code: groups packed apart, padded slots zero and attended with +1
            layout = pack_visible_by_group(tokens, mask.token_visible(), (num_agents, num_agents, num_lanes))
            encoder_padding = layout.key_padding_mask.to(tokens.dtype)
        encoded = layout.tokens
        for block in self.blocks:
            encoded = block(encoded, encoder_padding)
        encoded = self.decoder_embed(self.norm(encoded))

        batch_size, dim = tokens.shape[0], tokens.shape[-1]
        mask_tokens = torch.cat(
            [
                self.history_mask_token.expand(batch_size, num_agents, dim),
                self.future_mask_token.expand(batch_size, num_agents, dim),
                self.lane_mask_token.expand(batch_size, num_lanes, dim),
            ],
            dim=1,
        )
        decoded = unpack_into(mask_tokens, encoded, layout) + self.decoder_pos_embed(positions)
        decoder_padding = torch.cat([~agents, ~with_future, ~lanes], dim=1)
        for block in self.decoder_blocks:
            decoded = block(decoded, decoder_padding)
        decoded = self.decoder_norm(decoded)

        x_hat = self.history_pred(decoded[:, :num_agents]).view(batch_size, num_agents, self.config.history_steps, XY)
        y_hat = self.future_pred(decoded[:, num_agents : 2 * num_agents]).view(
            batch_size, num_agents, self.config.future_steps, XY
        )
        lane_hat = self.lane_pred(decoded[:, 2 * num_agents :]).view(batch_size, num_lanes, CENTERLINE_NUM_POINTS, XY)
        return self._losses(batch, mask, x_hat, y_hat, lane_hat)

    def _losses(
        self, batch: scene.Batch, mask: SceneMask, x_hat: Tensor, y_hat: Tensor, lane_hat: Tensor
    ) -> dict[str, Tensor]:
        agents = scene.agent_valid(batch)
        history_observed = ~scene.tensor(batch, "x_padding_mask")[..., :scene.history_steps(batch)]
        history_target = scene.tensor(batch, "x_positions") - scene.tensor(batch, "x_centers").unsqueeze(-2)
        history_hidden = agents & ~mask.history_visible
        history_loss = masked_l1(x_hat, history_target, history_observed & history_hidden.unsqueeze(-1))

        future_hidden = agents & ~mask.future_visible
        if mask.future_tokens is not None:  # no future token, nothing to reconstruct
            future_hidden = future_hidden & mask.future_tokens
        future_observed = scene.future_step_valid(batch)
        future_loss = masked_l1(y_hat, scene.tensor(batch, "y"), future_observed & future_hidden.unsqueeze(-1))

        lane_observed = ~scene.tensor(batch, "lane_padding_mask")
        lane_hidden = scene.lane_valid(batch) & ~mask.lane_visible
        lane_loss = masked_mse(lane_hat, scene.lane_offsets(batch), lane_observed & lane_hidden.unsqueeze(-1))

        w_future, w_history, w_lane = self.config.effective_loss_weights()
        loss = w_future * future_loss + w_history * history_loss + w_lane * lane_loss
        return {
            "loss": loss,
            "future_loss": future_loss.detach(),
            "history_loss": history_loss.detach(),
            "lane_loss": lane_loss.detach(),
            "x_hat": x_hat,
            "y_hat": y_hat,
            "lane_hat": lane_hat,
            "history_visible": mask.history_visible,
            "future_visible": mask.future_visible,
            "lane_visible": mask.lane_visible,
        }
