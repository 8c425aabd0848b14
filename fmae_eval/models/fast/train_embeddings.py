"""The fast training path of the agent and lane embeddings: the same function, with autograd.

Exact rewrites of the train-mode modules (see ``train_fast``), computed from the modules'
own parameters at every call, so gradients reach them as in the reference:

- ``lane_embedding_train``: the mini-PointNet's 1x1 convolutions as matrix products over
  (rows, points, channels); the second stage's first convolution split into its pooled half
  (once per lane) and its per-point half, so the [pooled, per-point] concatenation is never
  built. Padded lane slots whose statistics the BatchNorms must include (the paper's code embeds
  every slot of the padded batch, padded ones as zero inputs) are not computed point by point:
  a zero input gives the same vector at each of their points, so they enter the statistics in
  closed form, as one vector counted ``padded points`` times.
- ``agent_embedding_train``: the pyramid on the suffix of each level its output reads (see
  ``agent_inference``; unread positions have zero gradient), neighbourhood attention as a banded
  softmax (no gathers, so no scatters in backward), convolutions as matrix products, and the
  laterals, upsampling and final convolution composed into one affine map built from the weights
  in the graph.

Drop path draws from the global RNG exactly as the reference does (one mask per call, of the
same shape), so both paths agree sample by sample.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.models.fast.agent_inference import (
    band_mask,
    compose_head,
    level_lengths,
    plan,
)
from fmae_eval.models.fast.inference import conv1d_channels_last, conv_weight_as_linear, linear, sequential
from fmae_eval.models.fast.submodules import level_blocks, pointnet_stage, pyramid_levels
from fmae_eval.models.nets.agent_embedding import (
    CONV_PADDING,
    DOWNSAMPLE_STRIDE,
    AgentEmbedding,
    NALayer,
)
from fmae_eval.models.nets.layers import LaneEmbedding


def _bn_train(bn: nn.BatchNorm1d, x: Tensor, constant: Tensor, constant_count: int) -> tuple[Tensor, Tensor]:
    """Train-mode BatchNorm over the rows of ``x`` (n, C) plus ``constant_count`` more rows equal to
    ``constant`` (C,); updates the running statistics as ``bn`` would. Returns both normalised."""
    count = x.shape[0] + constant_count
    if constant_count == 0 and bn.momentum is not None:
        y = F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, True, bn.momentum, bn.eps)
        if bn.track_running_stats and bn.num_batches_tracked is not None:
            bn.num_batches_tracked.add_(1)
        return y, constant
    # statistics and normalisation in float32 at least, as torch's batch_norm does for a bfloat16 input
    # under autocast (its sums and differences rounded to 8 bits would lose most of the variance)
    compute = torch.promote_types(x.dtype, torch.float32)
    x, constant = x.to(compute), constant.to(compute)
    mean = (x.sum(dim=0) + constant_count * constant) / count
    var = ((x - mean).square().sum(dim=0) + constant_count * (constant - mean).square()) / count
    scale = torch.rsqrt(var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -mean * scale if bn.bias is None else bn.bias - mean * scale
    # tracking running statistics means all three buffers exist (torch's _NormBase)
    running_mean, running_var, batches = bn.running_mean, bn.running_var, bn.num_batches_tracked
    if bn.track_running_stats and running_mean is not None and running_var is not None and batches is not None:
        with torch.no_grad():
            batches.add_(1)
            factor = 1.0 / float(batches) if bn.momentum is None else bn.momentum
            running_mean.mul_(1.0 - factor).add_(mean.detach(), alpha=factor)
            unbiased = var.detach() * (count / max(count - 1, 1))
            running_var.mul_(1.0 - factor).add_(unbiased, alpha=factor)
    return torch.addcmul(shift, x, scale), torch.addcmul(shift, constant, scale)


CHUNK_ELEMENTS = 1 << 18  # a reduction's temporaries per chunk of rows: about a core's L2 cache, reused


def _centered_square_sums(x: Tensor, mean: Tensor) -> Tensor:
    """Per column of ``x`` (n, C): sum of (x - mean)^2, over cache-sized chunks of rows (no (n, C)
    temporary: a fresh one of tens of MiB costs more in page faults than the arithmetic)."""
    total = x.new_zeros(x.shape[1])
    for part in x.split(max(1, CHUNK_ELEMENTS // max(1, x.shape[1]))):
        total += (part - mean).square_().sum(dim=0)
    return total


def _centered_dot_sums(u: Tensor, x: Tensor, mean: Tensor) -> Tensor:
    """Per column: sum of u * (x - mean), over chunks of rows as ``_centered_square_sums``."""
    total = x.new_zeros(x.shape[1])
    step = max(1, CHUNK_ELEMENTS // max(1, x.shape[1]))
    for part_u, part_x in zip(u.split(step), x.split(step)):
        total += (part_x - mean).mul_(part_u).sum(dim=0)
    return total


class _BatchNormReLU(torch.autograd.Function):
    """ReLU of a train-mode BatchNorm over the rows of ``x`` (n, C) plus ``count`` rows equal to ``constant``
    (C,), in few passes over ``x``: the statistics as ``_bn_train`` takes them (the mean, then the centered
    squares, both with the constant rows), without (n, C) temporaries; the normalisation and ReLU in one
    new tensor; and a backward written out (the BatchNorm gradient with the constant rows in it, computed
    in place in the ReLU's gradient) instead of autograd's graph of a dozen elementwise steps, each a new
    (n, C) tensor.

    Returns relu(BN(x)), relu(BN(constant)) and the batch mean and (biased) variance (for the running
    statistics; not differentiable). ``constant`` stands for ``count`` identical rows whose outputs are
    one vector: the gradient arriving at it is theirs summed (what the callers' closed forms give)."""

    @staticmethod
    def forward(ctx, x: Tensor, constant: Tensor, weight: Tensor | None, bias: Tensor | None, count: int,
                eps: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        total = x.shape[0] + count
        mean = (x.sum(dim=0) + count * constant) / total
        var = (_centered_square_sums(x, mean) + count * (constant - mean).square()) / total
        inv = torch.rsqrt(var + eps)
        scale = inv if weight is None else inv * weight
        shift = -mean * scale if bias is None else bias - mean * scale
        out = torch.addcmul(shift, x, scale).clamp_min_(0.0)
        out_constant = torch.addcmul(shift, constant, scale).clamp_min_(0.0)
        ctx.save_for_backward(x, constant, weight, mean, inv, out, out_constant)
        ctx.count = count
        ctx.mark_non_differentiable(mean, var)
        return out, out_constant, mean, var

    @staticmethod
    def backward(ctx, grad_out: Tensor, grad_constant: Tensor, *_: Tensor) -> tuple[Tensor | None, ...]:
        x, constant, weight, mean, inv, out, out_constant = ctx.saved_tensors
        count = ctx.count
        total = x.shape[0] + count
        # gradients at the BatchNorm's outputs (through the ReLU)
        u = torch.ops.aten.threshold_backward(grad_out, out, 0.0)
        u_constant = grad_constant * (out_constant > 0)
        constant_hat = (constant - mean) * inv
        sum_u = u.sum(dim=0) + u_constant  # over every row: the gradient of the shift
        # sum of u * normalised x over every row: the gradient of the scale
        sum_u_hat = _centered_dot_sums(u, x, mean) * inv + u_constant * constant_hat
        gain = inv if weight is None else inv * weight
        grad_x = grad_k = None
        if ctx.needs_input_grad[1]:
            grad_k = gain * (u_constant - count * sum_u / total - count * constant_hat * sum_u_hat / total)
        grad_weight = sum_u_hat if weight is not None and ctx.needs_input_grad[2] else None
        grad_bias = sum_u if ctx.needs_input_grad[3] else None
        if ctx.needs_input_grad[0]:
            # d x_j = gain (u_j - sum_u / N - x_hat_j sum_u_hat / N) = gain u_j + b x_j + d, into u
            b = -gain * inv * sum_u_hat / total
            d = -gain * sum_u / total - b * mean
            grad_x = u.mul_(gain).addcmul_(x, b).add_(d)
        return grad_x, grad_k, grad_weight, grad_bias, None, None


def batchnorm_relu_train(bn: nn.BatchNorm1d, x: Tensor, constant: Tensor, constant_count: int) -> tuple[Tensor, Tensor]:
    """relu(``_bn_train(bn, x, constant, constant_count)``), both outputs: fused (``_BatchNormReLU``) when
    there are constant rows, with the running statistics updated as ``bn`` would."""
    if constant_count == 0:
        y, y_constant = _bn_train(bn, x, constant, constant_count)
        return y.relu(), y_constant.relu()
    compute = torch.promote_types(x.dtype, torch.float32)  # as ``_bn_train``: float32 statistics under autocast
    out, out_constant, mean, var = _BatchNormReLU.apply(x.to(compute), constant.to(compute), bn.weight, bn.bias,
                                                        constant_count, bn.eps)
    running_mean, running_var, batches = bn.running_mean, bn.running_var, bn.num_batches_tracked
    if bn.track_running_stats and running_mean is not None and running_var is not None and batches is not None:
        count = x.shape[0] + constant_count
        with torch.no_grad():
            batches.add_(1)
            factor = 1.0 / float(batches) if bn.momentum is None else bn.momentum
            running_mean.mul_(1.0 - factor).add_(mean, alpha=factor)
            running_var.mul_(1.0 - factor).add_(var * (count / max(count - 1, 1)), alpha=factor)
    return out, out_constant


def lane_embedding_train(module: LaneEmbedding, points: Tensor, padded_slots: int) -> Tensor:
    """Train-mode ``module`` over (rows, P, in) real lanes, its BatchNorm statistics also counting
    ``padded_slots`` zero-input lane slots (whose outputs are not returned). -> (rows, out)."""
    conv1, bn1, _, conv2 = pointnet_stage(module.first_conv)
    conv3, bn2, _, conv4 = pointnet_stage(module.second_conv)
    rows, num_points = points.shape[:2]
    padded_points = padded_slots * num_points
    if rows == 0 and padded_points == 0:
        return points.new_zeros(0, conv4.out_channels)
    second = conv2.out_channels
    w3 = conv3.weight[:, :, 0]
    h = linear(points, conv1.weight[:, :, 0], conv1.bias).flatten(0, 1)
    pad_h = conv1.bias if conv1.bias is not None else points.new_zeros(conv1.out_channels)
    h, pad_h = batchnorm_relu_train(bn1, h, pad_h, padded_points)
    f = linear(h, conv2.weight[:, :, 0], conv2.bias).view(rows, num_points, second)
    pad_f = linear(pad_h, conv2.weight[:, :, 0], conv2.bias)
    # conv3 over [pooled, per point] = its pooled half once per lane + its per-point half; max (not amax)
    # as the reference pools: its backward routes each channel's gradient to one point, as the reference's
    lane_term = linear(f.max(dim=1).values, w3[:, :second], conv3.bias)
    g = linear(f, w3[:, second:]).add_(lane_term.unsqueeze(1)).flatten(0, 1)  # in place: no second (n, C)
    pad_g = linear(pad_f, w3[:, second:]) + linear(pad_f, w3[:, :second], conv3.bias)
    g, _ = batchnorm_relu_train(bn2, g, pad_g, padded_points)
    out = linear(g.view(rows, num_points, -1), conv4.weight[:, :, 0]).max(dim=1).values
    return out if conv4.bias is None else out + conv4.bias


def _drop_path(module: nn.Module, x: Tensor) -> Tensor:
    """``DropPath.forward`` of ``module`` (the same draw from the global RNG)."""
    return module(x)


def _na_block_train(block: NALayer, mask: Tensor, x: Tensor, skip: int) -> Tensor:
    """An NA block on a suffix: ``x`` from its first window start; outputs from ``skip`` positions later."""
    attn = block.attn
    heads, head_dim = attn.num_heads, attn.head_dim
    dim = heads * head_dim
    rows = x.shape[0]
    qkv = linear(block.norm1(x), attn.qkv.weight, attn.qkv.bias)
    q = (qkv[:, skip:, :dim] * attn.scale).unflatten(-1, (heads, head_dim)).transpose(1, 2)
    k = qkv[:, :, dim : 2 * dim].unflatten(-1, (heads, head_dim)).transpose(1, 2)
    v = qkv[:, :, 2 * dim :].unflatten(-1, (heads, head_dim)).transpose(1, 2)
    weights = (torch.matmul(q, k.transpose(-1, -2)) + mask).softmax(dim=-1)
    mixed = torch.matmul(weights, v).transpose(1, 2).reshape(rows, -1, dim)
    x = x[:, skip:] + _drop_path(block.drop_path, linear(mixed, attn.proj.weight, attn.proj.bias))
    return x + _drop_path(block.drop_path, sequential(block.mlp, block.norm2(x)))


def agent_embedding_train(module: AgentEmbedding, x: Tensor) -> Tensor:
    """Train-mode ``module.forward(x)``: (rows, L, in_channels) -> (rows, out_dim)."""
    length = x.shape[1]
    lengths = level_lengths(length, len(module.levels))
    head, head_bias = compose_head(module, lengths, x.dtype)  # in the graph of the lateral and fpn weights
    levels = plan(module, length, head)
    dtype = x.dtype
    h = conv1d_channels_last(x, 0, length, conv_weight_as_linear(module.embed.proj.weight), module.embed.proj.bias,
                             1, CONV_PADDING, levels[0].starts[0], length)
    features = []
    for i, (level, level_plan) in enumerate(zip(pyramid_levels(module), levels)):
        if level_plan.full:
            for block in level_blocks(level):
                h = block(h)
        else:
            starts = level_plan.starts
            for d, block in enumerate(level_blocks(level)):
                mask = band_mask(block.attn.rpb, level_plan.length, block.attn.kernel_size, starts[d], starts[d + 1])
                h = _na_block_train(block, mask, h, starts[d + 1] - starts[d])
        out_start = level_plan.starts[-1]
        positions = head[i].positions
        if positions:
            index = torch.tensor([p - out_start for p in positions], device=h.device)
            features.append(module.level_norm(i)(h.index_select(1, index)).flatten(1))
        if level.downsample is not None:
            nxt = levels[i + 1]
            weight = conv_weight_as_linear(level.downsample.reduction.weight)
            h = conv1d_channels_last(h, out_start, level_plan.length, weight, level.downsample.reduction.bias,
                                     DOWNSAMPLE_STRIDE, CONV_PADDING, nxt.starts[0], nxt.length)
            h = level.downsample.norm(h)
    head_weight = torch.cat([part.weight for part in head], dim=1).to(dtype)
    return linear(torch.cat(features, dim=1), head_weight, head_bias.to(dtype))
