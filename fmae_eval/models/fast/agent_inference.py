"""The fast eval path of ``AgentEmbedding``: only the work its output reads.

The embedding is the final convolution at the last step of the finest level.
Traced back (see ``plan``):

- the final convolution reads the summed laterals at the last two steps; a
  lateral convolution reads three positions of its level's normed output; linear
  upsampling (``align_corners=False``) reads at most two coarser positions per
  finer one. Laterals, upsampling and the final convolution are all linear, so
  they compose into one matrix over the normed level outputs at a few positions
  (steps 47..49, 22..24 and 10..12 for a 50-step history);
- a level's output is needed from the first of those positions and of the
  inputs the next level's stride-2 convolution reads;
- an NA block's outputs from position s on need its inputs from the start of
  s's window (NATTEN's windows are clamped at the ends); its MLP is per position.

So each level runs on a suffix of its sequence (for 50 steps: from step 15 of
level 0, 9 of level 1, 6 of level 2), each block producing a shorter suffix,
and attention is a banded softmax over that suffix whose additive mask holds
the relative position bias inside each query's window and -inf outside it.
A level shorter than its kernel (zero-padded by the reference) runs the
reference blocks on its whole sequence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor
from torch.nn import functional as F

from fmae_eval.models.fast.inference import (
    cached,
    chunk_rows,
    conv1d_channels_last,
    conv_weight_as_linear,
    linear,
    linear_act,
    linear_add,
    softmax_,
    uses_onednn,
)
from fmae_eval.models.fast.submodules import lateral_convs, level_blocks, pyramid_levels
from fmae_eval.models.nets.agent_embedding import (
    CONV_KERNEL,
    CONV_PADDING,
    DOWNSAMPLE_STRIDE,
    AgentEmbedding,
    NALayer,
    NALevel,
)
from fmae_eval.models.nets.layers import Mlp


def window_start(query: int, length: int, kernel: int) -> int:
    """First key of ``query``'s window (NATTEN 0.14, ``length >= kernel``)."""
    return min(max(query - kernel // 2, 0), length - kernel)


def level_lengths(length: int, num_levels: int) -> list[int]:
    """The sequence length of each of `num_levels` levels for a `length`-step input (stride-2 convolutions)."""
    out = [length]
    for _ in range(num_levels - 1):
        out.append((out[-1] + 2 * CONV_PADDING - CONV_KERNEL) // DOWNSAMPLE_STRIDE + 1)
    return out


def interpolation_matrix(src: int, dst: int) -> Tensor:
    """(dst, src) float64 weights of ``F.interpolate(mode="linear", align_corners=False)``."""
    eye = torch.eye(src, dtype=torch.float64).unsqueeze(0)  # src channels, each a unit impulse
    return F.interpolate(eye, size=dst, mode="linear", align_corners=False)[0].T


def _accumulate(table: dict[int, Tensor], key: int, value: Tensor) -> None:
    table[key] = table[key] + value if key in table else value


def _conv_taps(position: int, length: int) -> list[tuple[int, int]]:
    """(tap, input position) pairs a stride-1, padding-1 convolution reads at ``position``."""
    taps = []
    for w in range(CONV_KERNEL):
        p = position - CONV_PADDING + w
        if 0 <= p < length:
            taps.append((w, p))
    return taps


@dataclass(frozen=True)
class HeadLevel:
    """The composed head's share of one level: normed outputs at ``positions`` times ``weight``."""

    positions: tuple[int, ...]
    weight: Tensor  # (out_dim, len(positions) * level dim), float64


def compose_head(module: AgentEmbedding, lengths: list[int],
                 dtype: torch.dtype = torch.float64) -> tuple[list[HeadLevel], Tensor]:
    """Laterals + top-down upsampling + final conv at the last step, as one affine map (in ``dtype``;
    differentiable in the weights when run with autograd)."""
    fpn = module.fpn_conv
    fpn_weight = fpn.weight.to(dtype)
    bias = fpn.bias.to(dtype).clone() if fpn.bias is not None else fpn_weight.new_zeros(fpn_weight.shape[0])
    carried: dict[int, Tensor] = {}  # summed-lateral position -> (out, out) coefficient
    for w, p in _conv_taps(lengths[0] - 1, lengths[0]):
        _accumulate(carried, p, fpn_weight[:, :, w])
    levels = []
    for i, length in enumerate(lengths):
        lateral = lateral_convs(module)[i]
        weight = lateral.weight.to(dtype)
        per_position: dict[int, Tensor] = {}
        for t, coef in carried.items():
            if lateral.bias is not None:
                bias += coef @ lateral.bias.to(dtype)
            for w, p in _conv_taps(t, length):
                _accumulate(per_position, p, coef @ weight[:, :, w])
        positions = tuple(sorted(per_position))
        levels.append(HeadLevel(positions, torch.cat([per_position[p] for p in positions], dim=1)))
        if i + 1 < len(lengths):
            up = interpolation_matrix(lengths[i + 1], length)
            coarser: dict[int, Tensor] = {}
            for t, coef in carried.items():
                for u in up[t].nonzero().flatten().tolist():
                    _accumulate(coarser, u, float(up[t, u]) * coef)
            carried = coarser
    return levels, bias


@dataclass(frozen=True)
class LevelPlan:
    """``starts[d]``: first position of block d's input; ``starts[-1]``: first output position."""

    length: int
    starts: tuple[int, ...]
    full: bool  # shorter than the kernel: the reference blocks run on the whole sequence


def plan(module: AgentEmbedding, length: int, head: list[HeadLevel]) -> list[LevelPlan]:
    """Per level, the suffix each block must compute for the positions `head` reads (see the module docstring)."""
    lengths = level_lengths(length, len(module.levels))
    pyramid = pyramid_levels(module)
    levels: list[LevelPlan] = []
    next_needs: int | None = None  # first input position the next level reads
    for i in reversed(range(len(lengths))):
        level_length, blocks = lengths[i], level_blocks(pyramid[i])
        kernel = blocks[0].attn.kernel_size
        start = min(head[i].positions) if head[i].positions else level_length - 1
        if next_needs is not None:
            start = min(start, max(0, DOWNSAMPLE_STRIDE * next_needs - CONV_PADDING))
        if level_length < kernel:
            levels.append(LevelPlan(level_length, (0,) * (len(blocks) + 1), True))
        else:
            starts = [start]
            for _ in blocks:
                starts.append(window_start(starts[-1], level_length, kernel))
            levels.append(LevelPlan(level_length, tuple(reversed(starts)), False))
        next_needs = levels[-1].starts[0]
    return levels[::-1]


def band_mask(rpb: Tensor, length: int, kernel: int, key_start: int, query_start: int) -> Tensor:
    """(heads, Lq, Lk) additive mask: rpb[(j - i) + k - 1] inside query i's window, -inf outside."""
    queries = torch.arange(query_start, length, device=rpb.device)
    keys = torch.arange(key_start, length, device=rpb.device)
    first = (queries - kernel // 2).clamp(0, length - kernel)
    inside = (keys[None, :] >= first[:, None]) & (keys[None, :] < first[:, None] + kernel)
    index = (keys[None, :] - queries[:, None] + kernel - 1).clamp(0, 2 * kernel - 2)
    return rpb[:, index].masked_fill(~inside, float("-inf"))


@dataclass(frozen=True)
class BlockWeights:
    """An NA block's attention, rewritten: the key bias adds the same q . b_k to all of a query's
    logits (softmax ignores it) and the value bias passes through the softmax's convex combination
    unchanged (so it joins the output projection's bias)."""

    qkv_weight: Tensor  # (3 dim, dim), q rows pre-scaled; applied without bias
    q_bias: Tensor  # (dim,) pre-scaled
    proj_bias: Tensor  # (dim,) proj.bias + proj.weight @ v bias


def _block_weights(block: NALayer) -> BlockWeights:
    attn = block.attn
    dim = attn.num_heads * attn.head_dim
    weight, dtype = attn.qkv.weight, attn.qkv.weight.dtype
    scale = torch.ones(3 * dim, dtype=torch.float64, device=weight.device)
    scale[:dim] = attn.scale
    qkv_bias = attn.qkv.bias.double() if attn.qkv.bias is not None else weight.new_zeros(3 * dim, dtype=torch.float64)
    proj_weight = attn.proj.weight.double()
    proj_bias = attn.proj.bias.double() if attn.proj.bias is not None else proj_weight.new_zeros(dim)
    return BlockWeights(
        qkv_weight=(weight.double() * scale[:, None]).to(dtype),
        q_bias=(qkv_bias[:dim] * attn.scale).to(dtype),
        proj_bias=(proj_bias + proj_weight @ qkv_bias[2 * dim :]).to(dtype),
    )


# per sequence length: the level plans, each level's band masks per block, the composed head's levels,
# its weight and its bias (see ``_for_length``)
Prepared = tuple[list[LevelPlan], list[list[Tensor]], list[HeadLevel], Tensor, Tensor]


@dataclass
class PyramidWeights:
    """Derived weights of one parameter state; plans and masks are filled per sequence length."""

    tokenizer: Tensor
    qkv: list[list[BlockWeights]]  # per level and block
    downsample: list[Tensor | None]
    lateral_dim: int
    dtype: torch.dtype
    per_length: dict[int, Prepared] = field(default_factory=dict)


def _build(module: AgentEmbedding) -> PyramidWeights:
    levels = pyramid_levels(module)
    qkv = [[_block_weights(block) for block in level_blocks(level)] for level in levels]
    downsample: list[Tensor | None] = [
        None if level.downsample is None else conv_weight_as_linear(level.downsample.reduction.weight)
        for level in levels
    ]
    return PyramidWeights(
        tokenizer=conv_weight_as_linear(module.embed.proj.weight),
        qkv=qkv,
        downsample=downsample,
        lateral_dim=module.fpn_conv.weight.shape[0],
        dtype=module.fpn_conv.weight.dtype,
    )


def _for_length(module: AgentEmbedding, weights: PyramidWeights, length: int) -> Prepared:
    if length not in weights.per_length:
        with torch.inference_mode(False), torch.no_grad():
            lengths = level_lengths(length, len(module.levels))
            head, bias = compose_head(module, lengths)
            levels = plan(module, length, head)
            masks: list[list[Tensor]] = []
            for level, level_plan in zip(pyramid_levels(module), levels):
                masks.append([] if level_plan.full else [
                    band_mask(block.attn.rpb, level_plan.length, block.attn.kernel_size,
                              level_plan.starts[d], level_plan.starts[d + 1])
                    for d, block in enumerate(level_blocks(level))
                ])
            device = module.fpn_conv.weight.device
            head_weight = torch.cat([h.weight for h in head], dim=1).to(weights.dtype).to(device)
            weights.per_length[length] = (levels, masks, head, head_weight, bias.to(weights.dtype).to(device))
    return weights.per_length[length]


def _na_block(block: NALayer, weights: BlockWeights, mask: Tensor, x: Tensor, skip: int) -> Tensor:
    """One NA block on a suffix: ``x`` holds its input from the window start, outputs start ``skip`` later."""
    attn = block.attn
    heads, head_dim = attn.num_heads, attn.head_dim
    dim = heads * head_dim
    rows = x.shape[0]
    qkv = linear(block.norm1(x), weights.qkv_weight)  # no bias: see ``BlockWeights``
    q = qkv[:, skip:, :dim].add_(weights.q_bias).unflatten(-1, (heads, head_dim)).transpose(1, 2)
    k = qkv[:, :, dim : 2 * dim].unflatten(-1, (heads, head_dim)).transpose(1, 2)
    v = qkv[:, :, 2 * dim :].unflatten(-1, (heads, head_dim)).transpose(1, 2)
    logits = torch.matmul(q, k.transpose(-1, -2))
    if logits.dtype == mask.dtype:
        logits += mask
    else:  # autocast: bfloat16 products plus the float32 bias, summed and normalised in float32 as the reference
        logits = logits.to(mask.dtype) + mask
    mixed = torch.matmul(softmax_(logits), v).transpose(1, 2).reshape(rows, -1, dim)
    x = linear_add(mixed, attn.proj.weight, weights.proj_bias, x[:, skip:])
    return _mlp_residual_(block.mlp, block.norm2(x), x.contiguous())


def _mlp_residual_(mlp: Mlp, normed: Tensor, x: Tensor) -> Tensor:
    """``x + mlp(normed)``: fused into oneDNN's product where ``linear`` runs it, else into ``x``
    (contiguous), fc2 accumulating onto it; no separate sum either way."""
    hidden = linear_act(mlp.fc1, mlp.act, normed)
    if hidden.dtype != x.dtype or mlp.fc2.weight.dtype != x.dtype:  # autocast: fc2 gives bfloat16
        return x + mlp.fc2(hidden)
    if uses_onednn(hidden, mlp.fc2.weight, mlp.fc2.bias):
        return linear_add(hidden, mlp.fc2.weight, mlp.fc2.bias, x)  # the sum fused into the product
    if mlp.fc2.bias is not None:
        x += mlp.fc2.bias
    x.view(-1, x.shape[-1]).addmm_(hidden.view(-1, hidden.shape[-1]), mlp.fc2.weight.t())
    return x


def _level_width(level: NALevel, level_plan: LevelPlan) -> int:
    """Floats per row of the largest activation of one level (to size chunks)."""
    block = level_blocks(level)[0]
    keys = level_plan.length - level_plan.starts[0]
    queries = level_plan.length - level_plan.starts[1] if len(level_plan.starts) > 1 else keys
    return max(block.mlp.fc1.out_features * queries, block.attn.num_heads * queries * keys,
               3 * block.attn.num_heads * block.attn.head_dim * keys)


def _run_level(module: AgentEmbedding, weights: PyramidWeights, masks: list[Tensor], i: int,
               level_plan: LevelPlan, h: Tensor) -> Tensor:
    """Level i's blocks on its input suffix (rows, L - starts[0], dim) -> output suffix."""
    blocks = level_blocks(pyramid_levels(module)[i])
    if level_plan.full:
        for block in blocks:
            h = block(h)
        return h
    starts = level_plan.starts
    for d, block in enumerate(blocks):
        h = _na_block(block, weights.qkv[i][d], masks[d], h, starts[d + 1] - starts[d])
    return h


def _pyramid(module: AgentEmbedding, weights: PyramidWeights, prepared: Prepared, x: Tensor) -> Tensor:
    """Level by level over all rows, each level in cache-sized chunks of rows."""
    levels, masks, head, head_weight, head_bias = prepared
    length = x.shape[1]
    h = conv1d_channels_last(x, 0, length, weights.tokenizer, module.embed.proj.bias, 1, CONV_PADDING,
                             levels[0].starts[0], length)
    features = []
    for i, (level, level_plan) in enumerate(zip(pyramid_levels(module), levels)):
        step = chunk_rows(h, _level_width(level, level_plan))
        if step >= h.shape[0]:
            h = _run_level(module, weights, masks[i], i, level_plan, h)
        else:
            h = torch.cat([_run_level(module, weights, masks[i], i, level_plan, part) for part in h.split(step)])
        out_start = level_plan.starts[-1]
        positions = head[i].positions
        if positions:
            first = positions[0] - out_start
            if positions == tuple(range(positions[0], positions[0] + len(positions))):
                picked = h[:, first : first + len(positions)]
            else:
                picked = h[:, [p - out_start for p in positions]]
            features.append(module.level_norm(i)(picked).flatten(1))
        downsample = weights.downsample[i]
        if level.downsample is not None and downsample is not None:  # both or neither (``_build``)
            nxt = levels[i + 1]
            h = conv1d_channels_last(h, out_start, level_plan.length, downsample, None,
                                     DOWNSAMPLE_STRIDE, CONV_PADDING, nxt.starts[0], nxt.length)
            h = level.downsample.norm(h)
    return linear(torch.cat(features, dim=1), head_weight, head_bias)


def agent_embedding_fast(module: AgentEmbedding, x: Tensor) -> Tensor:
    """Equals ``module.forward(x)`` in eval mode: (rows, L, in_channels) -> (rows, out_dim)."""
    weights = cached(module, lambda: _build(module))
    prepared = _for_length(module, weights, x.shape[1])
    if x.shape[0] == 0:
        return x.new_empty(0, weights.lateral_dim)
    return _pyramid(module, weights, prepared, x)
