"""The fast inference path of a ``ForecastModel``, asked for explicitly: ``fast_forecaster(model)``.

The model's own modules compute the reference (the paper's computation, for training
and evaluation). A ``FastForecaster`` computes the same outputs from the same
parameters in less work: the agent and lane embeddings through their exact rewrites
(``agent_inference``, ``lane_inference``), and the Transformer encoder over the real
tokens only, packed (``encoder_inference``), the last block only for the tokens the
heads read. Outputs agree with the reference up to float rounding, except the rows
of ``y_hat_others`` of padded agents (which the reference fills with forecasts of
nothing): they are 0 here.

It reads the model's parameters at every call (derived weights are cached until a
parameter or buffer changes), so it follows ``load_state_dict`` and ``.to()``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, XY
from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.fast import encoder_inference
from fmae_eval.models.fast.agent_inference import agent_embedding_fast
from fmae_eval.models.fast.inference import sequential
from fmae_eval.models.fast.lane_inference import lane_embedding_fast
from fmae_eval.models.fast.side_by_side import map_side_by_side
from fmae_eval.models.fast.submodules import transformer_blocks
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.forecast import ForecastModel
from fmae_eval.models.nets.multiagent import MultiAgentModel

SPLIT_MIN_SCENARIOS = 8  # the smallest part of a batch run on a thread of its own (``_split_forward``)


@dataclass(frozen=True)
class PackedScene:
    """A batch's real tokens, embedded and packed for ``encoder_inference`` (padded slots left out)."""

    tokens: Tensor  # (T, dim): agent and lane embeddings plus type and position embeddings
    layout: encoder_inference.PackedLayout
    packed_index: Tensor  # (B, N + L) row of each agent and lane slot in ``tokens``, -1 where padded
    valid: Tensor  # (B, N + L) the real agent slots, then the real lane slots


def embed_packed(model: ForecastModel | MultiAgentModel, batch: scene.Batch, agents: Tensor) -> PackedScene:
    """The encoder's input tokens of the real ``agents`` (B, N) and real lanes of ``batch``, computed
    by the exact embedding rewrites from the parameters of ``model`` (a ``ForecastModel`` or a model
    with its encoder's modules, the ``MultiAgentModel``: hist_embed, lane_embed, actor_type_embed,
    lane_type_embed, pos_embed)."""
    lanes = scene.lane_valid(batch)
    num_agents = agents.shape[1]
    valid = torch.cat([agents, lanes], dim=1)
    layout = encoder_inference.pack(valid)
    packed_index = torch.full(valid.shape, -1, dtype=torch.long, device=valid.device)
    packed_index[valid] = torch.arange(layout.rank.shape[0], device=valid.device)
    agent_rows, lane_rows = packed_index[:, :num_agents][agents], packed_index[:, num_agents:][lanes]

    agent_tokens = agent_embedding_fast(model.hist_embed, scene.history_features(batch)[agents])
    agent_tokens = agent_tokens + model.actor_type_embed[scene.agent_types(batch)[agents]]
    lane_tokens = lane_embedding_fast(model.lane_embed, scene.lane_features(batch)[lanes]) + model.lane_type_embed[0]
    dtype = torch.promote_types(agent_tokens.dtype, lane_tokens.dtype)  # they may differ under autocast
    tokens = agent_tokens.new_empty(layout.rank.shape[0], model.config.encoder.embed_dim, dtype=dtype)
    tokens.index_copy_(0, agent_rows, agent_tokens.to(dtype))
    tokens.index_copy_(0, lane_rows, lane_tokens.to(dtype))
    positions = torch.cat([scene.agent_position_features(batch), scene.lane_position_features(batch)], dim=1)
    return PackedScene(sequential(model.pos_embed, positions[valid], add=tokens), layout, packed_index, valid)


class FastForecaster:
    """``forward(batch)`` / ``forecast_focal(batch)`` of an eval-mode ``ForecastModel``, without autograd.

    Where the rewrite does not apply (an attention layer of another kind; a scenario whose focal
    agent is padded), the model's reference computation runs instead. It runs on the device of the
    model and batch, and under autocast too, with the reference's precisions there: bfloat16 matrix
    products and attention; LayerNorm, softmax and the residual stream in float32 (docs/gpu.md).
    """

    def __init__(self, model: ForecastModel) -> None:
        self.model = model

    def __call__(self, batch: scene.Batch) -> dict[str, Tensor]:
        """Same as `forward(batch)`."""
        return self.forward(batch)

    @torch.no_grad()
    def forward(self, batch: scene.Batch) -> dict[str, Tensor]:
        """{"y_hat", "pi", "y_hat_others"} as ``ForecastModel.forward``."""
        if not self._applies(batch):
            return self.model(batch)
        return self._split_forward(batch, focal_only=False)

    @torch.no_grad()
    def forecast_focal(self, batch: scene.Batch) -> dict[str, Tensor]:
        """{"y_hat", "pi"} of the focal agents only (what ``fmae predict`` needs), which is less work still."""
        if not self._applies(batch):
            out = self.model(batch)
            return {"y_hat": out["y_hat"], "pi": out["pi"]}
        return self._split_forward(batch, focal_only=True)

    def _split_forward(self, batch: scene.Batch, focal_only: bool) -> dict[str, Tensor]:
        """``_forward``, on the CPU with T > 1 torch threads and at least 2 * SPLIT_MIN_SCENARIOS scenarios
        as min(T, scenarios // SPLIT_MIN_SCENARIOS) parts of the batch side by side (``map_side_by_side``),
        their outputs concatenated in order: the scenarios are independent of each other in eval mode
        (docs/performance.md, "One batch on several threads"). Under autocast, elsewhere than on the CPU or
        on one thread, the batch runs whole."""
        valid = scene.agent_valid(batch)
        size = valid.shape[0]
        parts = min(torch.get_num_threads(), size // SPLIT_MIN_SCENARIOS)
        if parts < 2 or valid.device.type != "cpu" or torch.is_autocast_enabled("cpu"):
            return self._forward(batch, focal_only)
        bounds = [size * i // parts for i in range(parts + 1)]
        values: dict[str, Any] = dict(batch)  # every value per scenario (``collate``): a tensor or a list
        pieces = [{k: v[a:b] for k, v in values.items()} for a, b in zip(bounds, bounds[1:])]
        outs = map_side_by_side(lambda piece: self._forward(piece, focal_only), pieces)
        return {key: torch.cat([out[key] for out in outs]) for key in outs[0]}

    def _applies(self, batch: scene.Batch) -> bool:
        model = self.model
        if any(m.training for m in model.modules()):
            raise ValueError("the fast forecaster computes the eval-mode model; call model.eval() first")
        return (
            all(encoder_inference.supports_fast_path(block) for block in transformer_blocks(model.blocks))
            and bool(scene.agent_valid(batch)[:, FOCAL_AGENT].all())
        )

    def _forward(self, batch: scene.Batch, focal_only: bool) -> dict[str, Tensor]:
        """``forward`` over real tokens only; see ``encoder_inference``.

        The last block computes outputs only for the tokens the heads read: the
        focal agents (``focal_only``) or all real agents.
        """
        model = self.model
        agents = scene.agent_valid(batch)
        batch_size, num_agents = agents.shape
        packed = embed_packed(model, batch, agents)
        tokens, layout, packed_index, valid = packed.tokens, packed.layout, packed.packed_index, packed.valid
        agent_rows = packed_index[:, :num_agents][agents]

        # agents come first in each scenario, so their ranks are those of a prefix of its tokens
        queries = packed_index[:, FOCAL_AGENT] if focal_only else agent_rows
        query_width = 1 if focal_only else int(agents.sum(dim=1).max())
        query_layout = encoder_inference.PackedLayout(
            batch_size, query_width, layout.scenario[queries], layout.rank[queries], layout.key_mask
        )
        blocks = transformer_blocks(model.blocks)
        for block in blocks[:-1]:
            tokens = encoder_inference.block_fast(block, tokens, layout)
        tokens = encoder_inference.block_fast(blocks[-1], tokens, layout, queries, query_layout)
        tokens = model.norm(tokens)  # (queries, dim), in the order of ``queries``

        if focal_only:
            y_hat, pi = model.decoder(tokens)
            return {"y_hat": y_hat, "pi": pi}
        agent_index = torch.arange(num_agents, device=valid.device).expand(batch_size, num_agents)[agents]
        focal = agent_index == FOCAL_AGENT
        y_hat, pi = model.decoder(tokens[focal])
        predicted = model.dense_predictor(tokens[~focal])  # its dtype is autocast's where that is on
        others = predicted.new_zeros(batch_size * max(0, num_agents - 1), AV2_FUTURE_NUM_TIMESTEPS * XY)
        if num_agents > 1:
            scenario = layout.scenario[queries][~focal]
            others.index_copy_(0, scenario * (num_agents - 1) + agent_index[~focal] - 1, predicted)
        return {"y_hat": y_hat, "pi": pi,
                "y_hat_others": others.view(batch_size, -1, AV2_FUTURE_NUM_TIMESTEPS, XY)}


def fast_forecaster(model: ForecastModel) -> FastForecaster:
    """The fast inference path of ``model`` (in eval mode); see ``FastForecaster``."""
    return FastForecaster(model)


def evaluation_forward(model: nn.Module) -> Callable[[scene.Batch], dict[str, Tensor]]:
    """What validation calls for ``model`` in eval mode: the fast path's ``forward`` for a ``ForecastModel``
    (``FastForecaster``: the same outputs up to float rounding, the rows of padded agents in ``y_hat_others``
    0, which the loss masks), else ``model`` itself (the other models have no fast path with the
    reference's ``forward``)."""
    if isinstance(model, ForecastModel):
        return fast_forecaster(model)
    return model
