"""The fast training path of both models: the reference's train-mode function, rewritten exactly.

``ForecastModel`` and ``PretrainModel`` compute the reference (the paper code's computation,
README "Where the paper's code departs from its text") in their modules. Training asks for the
fast path explicitly, as inference does with ``fast_forecaster``: ``training_forward(model)``
(what the trainers step unless ``--reference-step``) is a callable taking what ``model.forward``
takes and returning what it returns in train mode: the same losses from the same parameters, with
autograd, and the same draws from the RNG (drop path, masking), so both paths agree sample by
sample up to float rounding (tests/models/test_paper_semantics.py; ``bench/train_bench.py`` prints
the differences). It is an ``nn.Module`` holding the model, so a ``DistributedDataParallel`` can
wrap it; its parameters are the model's.

What is not computed, and why that is exact:

- Padded agents and lanes. Their tokens are masked as keys in every attention, so no real token
  reads them; the losses never read their outputs. The Transformer blocks run on the real tokens
  packed into one (tokens, dim) matrix; only attention sees a padded (B, width) layout.
- Padded lane slots in the lane BatchNorm statistics enter in closed form (``train_embeddings``).
- The MAE encoder's padded slots (the paper's float mask adds +1 to their scores): they start as
  zero tokens and stay identical to each other within a scenario (same input, same keys), so the
  ``p`` padded slots of a scenario are one token whose key gets ``1 + log p`` added to its score:
  ``p * exp(s + 1) = exp(s + 1 + log p)``, for the values as for the gradients.
- Work only unread outputs need (see ``train_embeddings``).

Outputs at padded slots (``y_hat_others`` of padded agents, reconstructions of padded or absent
tokens) are 0 here; the reference fills them with values nothing reads. The reference runs for a
batch whose focal agent is padded, or one holding a non-finite input value (see ``_finite_inputs``).
Under autocast (CPU or CUDA) the fast path runs with the reference's precisions: bfloat16 matrix
products and attention, float32 LayerNorm, softmax, BatchNorm statistics and residual stream
(tests/models/test_precision.py, docs/gpu.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.constants import (
    AV2_FUTURE_NUM_TIMESTEPS,
    CENTERLINE_NUM_POINTS,
    XY,
)
from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.fast.encoder_inference import supports_fast_path
from fmae_eval.models.fast.inference import linear, sequential
from fmae_eval.models.fast.submodules import transformer_blocks
from fmae_eval.models.fast.train_embeddings import (
    agent_embedding_train,
    lane_embedding_train,
)
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.forecast import ForecastModel
from fmae_eval.models.nets.layers import DropPath, TransformerBlock
from fmae_eval.models.nets.masking import SceneMask
from fmae_eval.models.nets.pretrain import PretrainModel


def applies(model: ForecastModel | PretrainModel, batch: scene.Batch) -> bool:
    """Whether the fast path computes this model's train-mode forward for this batch."""
    blocks = list(model.blocks) + list(getattr(model, "decoder_blocks", []))
    return (
        model.training
        and all(isinstance(b, TransformerBlock) and supports_fast_path(b) for b in blocks)
        and all(m.momentum is not None for m in model.lane_embed.modules() if isinstance(m, nn.BatchNorm1d))
        and bool(scene.agent_valid(batch)[:, FOCAL_AGENT].all())
        and _finite_inputs(batch)
    )


def _finite_inputs(batch: scene.Batch) -> bool:
    """No NaN or infinity in the batch's float tensors. The fast path skips work whose result is never
    read, and with it a non-finite input there; the reference carries it into the gradients (0 * NaN),
    which is how training notices bad features and stops, naming the scenario."""
    return all(bool(torch.isfinite(v).all()) for v in batch.values()
               if isinstance(v, Tensor) and v.is_floating_point())


@dataclass(frozen=True)
class Packed:
    """Tokens of a (B, T) layout that exist (``valid``), packed in order; attention's padded layout."""

    batch: int
    width: int  # attention slots per scenario
    scenario: Tensor  # (tokens,) scenario of each packed token
    slot: Tensor  # (tokens,) its index in the flattened (B * width) attention layout
    key_bias: Tensor | None  # (B, 1, 1, width): bool (True = a key) or float added to the scores; None: all keys
    # the packed tokens are in slot order (row-major), so a layout with every slot filled needs no scatter;
    # False where extra tokens were appended after the real ones (the MAE encoder's padding tokens)
    in_slot_order: bool = True


def pack(valid: Tensor, extra_key_bias: Tensor | None = None) -> Packed:
    """Layout of the True entries of ``valid`` (B, T). ``extra_key_bias`` (B,): one more slot per
    scenario after its tokens (the MAE encoder's padding), with that score bias (-inf: no slot)."""
    batch = valid.shape[0]
    counts = valid.sum(dim=1)
    extra = 0 if extra_key_bias is None else 1
    width = max(1, int(counts.max()) + extra)
    scenario, column = valid.nonzero(as_tuple=True)
    rank = (valid.cumsum(dim=1) - 1)[scenario, column]
    columns = torch.arange(width, device=valid.device)[None, :]
    if extra_key_bias is None:
        is_key = columns < counts[:, None]
        key_bias = None if bool(is_key.all()) else is_key[:, None, None, :]
    else:
        key_bias = torch.where(columns < counts[:, None], 0.0, float("-inf")).to(extra_key_bias.dtype)
        key_bias = key_bias.scatter(1, counts[:, None], extra_key_bias[:, None])[:, None, None, :]
    return Packed(batch, width, scenario, scenario * width + rank, key_bias)


def _drop_path(module: DropPath, x: Tensor, scenario: Tensor, batch: int) -> Tensor:
    """``DropPath`` on packed tokens: the reference's per-scenario draw (same shape, same RNG)."""
    if not module.training or module.rate == 0.0:
        return x
    keep = 1.0 - module.rate
    mask = x.new_empty((batch, 1, 1)).bernoulli_(keep).view(batch, 1)
    return x * mask[scenario] / keep


def block_train(block: TransformerBlock, x: Tensor, layout: Packed) -> Tensor:
    """``block`` (train mode) over packed tokens ``x`` (tokens, dim)."""
    attn = block.attn
    dim, heads = attn.embed_dim, attn.num_heads
    qkv = linear(block.norm1(x), attn.in_proj_weight, attn.in_proj_bias)
    slots = layout.batch * layout.width
    full = slots == x.shape[0] and layout.in_slot_order
    if full:
        spread = qkv
    else:
        spread = qkv.new_zeros(slots, 3 * dim).index_copy(0, layout.slot, qkv)
    q, k, v = spread.view(layout.batch, layout.width, 3, heads, dim // heads).permute(2, 0, 3, 1, 4).unbind(0)
    mixed = F.scaled_dot_product_attention(q, k, v, attn_mask=layout.key_bias)
    mixed = mixed.transpose(1, 2).reshape(slots, dim)
    if not full:
        mixed = mixed.index_select(0, layout.slot)
    mixed = linear(mixed, attn.out_proj.weight, attn.out_proj.bias)
    x = x + _drop_path(block.drop_path1, mixed, layout.scenario, layout.batch)
    return x + _drop_path(block.drop_path2, sequential(block.mlp, block.norm2(x)), layout.scenario, layout.batch)


def _lane_tokens(model: ForecastModel | PretrainModel, batch: scene.Batch) -> Tensor:
    """(real lanes, dim) lane embeddings, BatchNorm statistics as the reference takes them."""
    lanes = scene.lane_valid(batch)
    padded = 0 if model.config.encoder.bn_real_lanes_only else int(lanes.numel() - lanes.sum())
    return lane_embedding_train(model.lane_embed, scene.lane_features(batch)[lanes], padded)


def _scatter_rows(rows: Tensor, valid: Tensor) -> Tensor:
    """(B, K, ...) zeros with ``rows`` at the True entries of ``valid``."""
    out = rows.new_zeros(valid.numel(), *rows.shape[1:])
    out = out.index_copy(0, valid.reshape(-1).nonzero().squeeze(1), rows)
    return out.view(*valid.shape, *rows.shape[1:])


def _in_order(parts: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """Rows of several (B, K_i) groups [(valid_i, rows_i)], in the order of their concatenation
    (B, sum K_i) restricted to its valid entries; and that concatenated valid mask."""
    valid = torch.cat([v for v, _ in parts], dim=1)
    offsets, start = [], 0
    for v, _ in parts:
        index = torch.full(v.shape, -1, dtype=torch.long, device=v.device)
        count = int(v.sum())
        index[v] = torch.arange(start, start + count, device=v.device)
        offsets.append(index)
        start += count
    order = torch.cat(offsets, dim=1)[valid]
    return torch.cat([r for _, r in parts]).index_select(0, order), valid


def forecast_forward(model: ForecastModel, batch: scene.Batch) -> dict[str, Tensor]:
    """``ForecastModel.forward`` in train mode (see the module docstring)."""
    agents, lanes = scene.agent_valid(batch), scene.lane_valid(batch)
    batch_size, num_agents = agents.shape
    agent_tokens = agent_embedding_train(model.hist_embed, scene.history_features(batch)[agents])
    agent_tokens = agent_tokens + scene.type_rows(model.actor_type_embed, scene.agent_types(batch)[agents])
    lane_tokens = _lane_tokens(model, batch) + model.lane_type_embed[0]
    tokens, valid = _in_order([(agents, agent_tokens), (lanes, lane_tokens)])
    positions = torch.cat([scene.agent_position_features(batch), scene.lane_position_features(batch)], dim=1)
    tokens = sequential(model.pos_embed, positions[valid], add=tokens)
    layout = pack(valid)
    for block in transformer_blocks(model.blocks):
        tokens = block_train(block, tokens, layout)

    counts = valid.sum(dim=1)
    starts = counts.cumsum(0) - counts  # each scenario's first packed token; its agents come first
    agent_rows = starts[agents.nonzero()[:, 0]] + (agents.cumsum(dim=1) - 1)[agents]
    encoded = model.norm(tokens.index_select(0, agent_rows))  # (real agents, dim), scenario-major
    agent_index = torch.arange(num_agents, device=agents.device).expand(batch_size, num_agents)[agents]
    focal = agent_index == FOCAL_AGENT
    y_hat, pi = model.decoder(encoded[focal])
    others = sequential(model.dense_predictor, encoded[~focal])
    y_hat_others = _scatter_rows(others, agents[:, FOCAL_AGENT + 1 :])
    return {"y_hat": y_hat, "pi": pi,
            "y_hat_others": y_hat_others.view(batch_size, num_agents - 1, AV2_FUTURE_NUM_TIMESTEPS, XY)}


def _encoder_padding_bias(mask: SceneMask, dtype: torch.dtype) -> Tensor:
    """(B,) score bias of the one token standing for a scenario's padded encoder slots in the paper
    code's layout (each group packed to its largest visible count): 1 + log(slots), -inf if none."""
    padded = torch.zeros(mask.history_visible.shape[0], dtype=torch.long, device=mask.history_visible.device)
    for visible in (mask.history_visible, mask.future_visible, mask.lane_visible):
        counts = visible.sum(dim=1)
        padded += int(counts.max()) - counts if counts.numel() else counts
    bias = 1.0 + torch.log(padded.to(torch.float64))  # the +1.0 of the float mask, once per slot
    return torch.where(padded > 0, bias, float("-inf")).to(dtype)


def pretrain_forward(model: PretrainModel, batch: scene.Batch, mask: SceneMask) -> dict[str, Tensor]:
    """``PretrainModel.forward`` in train mode for a given mask (see the module docstring)."""
    agents, lanes = scene.agent_valid(batch), scene.lane_valid(batch)
    with_future = mask.futures(scene.has_future(batch))  # the futures that are tokens
    batch_size, num_agents = agents.shape
    num_lanes = lanes.shape[1]
    dim = model.config.encoder.embed_dim

    types = scene.type_rows(model.actor_type_embed, scene.agent_types(batch))
    hist = agent_embedding_train(model.hist_embed, scene.history_features(batch)[agents]) + types[agents]
    if bool(with_future.any()):
        fut = agent_embedding_train(model.future_embed, scene.future_features(batch)[with_future]) + types[with_future]
    else:  # as the reference's embed_rows: the module is not called (no drop-path draw)
        fut = hist.new_zeros(0, dim)
    lane = _lane_tokens(model, batch) + model.lane_type_embed[0]
    agent_pos = scene.agent_position_features(batch)
    lane_pos = scene.lane_position_features(batch)
    # every token that exists, in the reference's [histories, futures, lanes] order
    tokens, exists = _in_order([(agents, hist), (with_future, fut), (lanes, lane)])
    positions = torch.cat([agent_pos, agent_pos, lane_pos], dim=1)[exists]
    tokens = sequential(model.pos_embed, positions, add=tokens)

    visible = mask.token_visible()[exists]  # per existing token
    encoded = tokens[visible]
    visible_full = mask.token_visible()
    if model.config.mae_exclude_padding:
        layout = pack(visible_full)
    else:
        bias = _encoder_padding_bias(mask, tokens.dtype)
        layout = pack(visible_full, bias)
        with_pad = torch.isfinite(bias)
        pad_slots = with_pad.nonzero().squeeze(1)
        counts = visible_full.sum(dim=1)
        layout = Packed(layout.batch, layout.width, torch.cat([layout.scenario, pad_slots]),
                        torch.cat([layout.slot, pad_slots * layout.width + counts[pad_slots]]), layout.key_bias,
                        in_slot_order=False)
        encoded = torch.cat([encoded, encoded.new_zeros(pad_slots.shape[0], dim)])
    for block in transformer_blocks(model.blocks):
        encoded = block_train(block, encoded, layout)
    encoded = linear(model.norm(encoded[: int(visible.sum())]), model.decoder_embed.weight, model.decoder_embed.bias)

    num_tokens = tokens.shape[0]
    token_kind = torch.cat([torch.zeros(batch_size, num_agents, dtype=torch.long, device=agents.device),
                            torch.ones(batch_size, num_agents, dtype=torch.long, device=agents.device),
                            torch.full((batch_size, num_lanes), 2, dtype=torch.long, device=agents.device)],
                           dim=1)[exists]
    mask_tokens = torch.cat([model.history_mask_token[0], model.future_mask_token[0], model.lane_mask_token[0]])
    # under autocast the encoder's output is bfloat16: the reference casts the mask tokens to it (``unpack_into``)
    decoded = mask_tokens.index_select(0, token_kind).to(encoded.dtype)
    decoded = decoded.index_put((visible.nonzero().squeeze(1),), encoded)
    decoded = sequential(model.decoder_pos_embed, positions, add=decoded)
    layout = pack(exists)
    for block in transformer_blocks(model.decoder_blocks):
        decoded = block_train(block, decoded, layout)
    decoded = model.decoder_norm(decoded)
    assert decoded.shape[0] == num_tokens

    x_hat = _scatter_rows(sequential(model.history_pred, decoded[token_kind == 0]), agents)
    y_hat = _scatter_rows(sequential(model.future_pred, decoded[token_kind == 1]), with_future)
    lane_hat = _scatter_rows(sequential(model.lane_pred, decoded[token_kind == 2]), lanes)
    return model._losses(
        batch, mask,
        x_hat.view(batch_size, num_agents, model.config.history_steps, XY),
        y_hat.view(batch_size, num_agents, model.config.future_steps, XY),
        lane_hat.view(batch_size, num_lanes, CENTERLINE_NUM_POINTS, XY),
    )


class FastTraining(nn.Module):
    """``forward`` of a ``ForecastModel`` or ``PretrainModel`` through the fast path (see the module
    docstring), ``training_forward(model)``.

    Where the rewrite does not apply (eval mode, another attention layer, a padded focal
    agent, a non-finite input value: ``applies``) the model's own ``forward`` runs instead, so a call
    always returns what ``model(...)`` would.
    """

    def __init__(self, model: ForecastModel | PretrainModel) -> None:
        if not isinstance(model, (ForecastModel, PretrainModel)):
            raise TypeError(f"no fast training path for a {type(model).__name__}")
        super().__init__()
        self.model = model

    def forward(self, batch: scene.Batch, *args, **kwargs) -> dict[str, Tensor]:
        """What ``self.model(batch, *args, **kwargs)`` returns, through the fast path where it applies."""
        model = self.model
        if not applies(model, batch):
            return model(batch, *args, **kwargs)
        if isinstance(model, PretrainModel):
            return _pretrain(model, batch, *args, **kwargs)
        return forecast_forward(model, batch)


def _pretrain(model: PretrainModel, batch: scene.Batch, mask: SceneMask | None = None,
              generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """``pretrain_forward`` with the mask ``model.forward`` would use (``mask`` checked, or one drawn)."""
    return pretrain_forward(model, batch, model.mask_for(batch, mask, generator))


def training_forward(model: nn.Module) -> nn.Module:
    """What training steps for ``model``: its fast train-mode path (``FastTraining``) where there is
    one (``ForecastModel``, ``PretrainModel``), else ``model`` itself (the reference, e.g. the
    ``MultiAgentModel``, which has no fast training rewrite). Either way, calling the result computes
    what ``model.forward`` computes, from ``model``'s parameters."""
    if isinstance(model, (ForecastModel, PretrainModel)):
        return FastTraining(model)
    return model


def zero_gradient_parameters(model: nn.Module) -> set[str]:
    """Parameters whose training gradient is exactly zero in exact arithmetic (so any two computations
    of it differ only by rounding noise, and a relative comparison means nothing):

    - the lane embedding's biases before a train-mode BatchNorm: ``first_conv.0`` and
      ``second_conv.0``, and ``first_conv.3``, whose bias is the same at every point of a lane (max
      pooling passes it through) and so also reaches the second BatchNorm as a constant;
    - the forecasting head's last mode-logit bias (``decoder.pi.4``): it shifts every mode's logit
      alike, which the cross-entropy ignores.
    """
    names = {"lane_embed.first_conv.0.bias", "lane_embed.first_conv.3.bias", "lane_embed.second_conv.0.bias",
             "decoder.pi.4.bias"}
    return names & {name for name, _ in model.named_parameters()}
