"""The fast eval path of ``LaneEmbedding`` (the mini-PointNet): BatchNorm folded, biases moved.

Eval-mode BatchNorm is folded into the convolution before it; the pooled half of
the second stage's first convolution runs once per lane; its per-point half is
composed with the first stage's last convolution; biases that do not depend on
the point are added per lane (the first stage's last bias after its max, as
max(f + b) = max(f) + b, and the last convolution's bias after the final max).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fmae_eval.models.fast.inference import batchnorm_affine, cached, chunk_rows, linear, matmul_dtype
from fmae_eval.models.fast.submodules import pointnet_stage
from fmae_eval.models.nets.layers import LaneEmbedding


def folds_batchnorm(module: LaneEmbedding) -> bool:
    """Both BatchNorms have running statistics (what eval mode normalises with)."""
    return all(m.track_running_stats and m.running_mean is not None
               for m in (pointnet_stage(module.first_conv)[1], pointnet_stage(module.second_conv)[1]))


def _fast_weights(module: LaneEmbedding) -> tuple[Tensor, ...]:
    """The eval-mode PointNet as four affine maps (see ``lane_embedding_fast``), folded in float64."""
    conv1, bn1, _, conv2 = pointnet_stage(module.first_conv)
    conv3, bn2, _, conv4 = pointnet_stage(module.second_conv)
    dtype = conv1.weight.dtype

    def affine(conv: nn.Conv1d) -> tuple[Tensor, Tensor]:
        weight = conv.weight.double()[:, :, 0]
        bias = conv.bias.double() if conv.bias is not None else weight.new_zeros(weight.shape[0])
        return weight, bias

    w1, b1 = affine(conv1)
    scale1, shift1 = batchnorm_affine(bn1)
    w1, b1 = w1 * scale1[:, None], b1 * scale1 + shift1
    w2, b2 = affine(conv2)
    w3, b3 = affine(conv3)
    scale3, shift3 = batchnorm_affine(bn2)
    w3, b3 = w3 * scale3[:, None], b3 * scale3 + shift3
    second = w2.shape[0]
    w3_pooled, w3_point = w3[:, :second], w3[:, second:]
    # per point: features f = w2 h + b2 (max-pooled) and the second stage's per-point term w3_point f;
    # both biases are constant over a lane's points, so they are added per lane (b2 after the max,
    # w3_point b2 with the pooled term)
    w_point = torch.cat([w2, w3_point @ w2])
    b_lane = b3 + w3_point @ b2
    w4, b4 = affine(conv4)
    return tuple(t.to(dtype) for t in (w1, b1, w_point, b2, w3_pooled, b_lane, w4, b4))


def lane_embedding_fast(module: LaneEmbedding, points: Tensor) -> Tensor:
    """Equals ``module.forward(points)`` in eval mode (no autograd): (rows, P, in_channels) -> (rows, out_dim).

    Without BatchNorm running statistics there is nothing to fold: the module itself runs.
    """
    if not folds_batchnorm(module):
        return module(points)
    w1, b1, w_point, b2, w3_pooled, b_lane, w4, b4 = cached(module, lambda: _fast_weights(module))
    second = w3_pooled.shape[1]
    rows, num_points = points.shape[:2]
    out = points.new_empty(rows, w4.shape[0], dtype=matmul_dtype(points))  # autocast: bfloat16
    step = chunk_rows(points, num_points * 2 * second)
    for s in range(0, rows, step):
        h = linear(points[s : s + step], w1, b1, "relu")
        per_point = linear(h, w_point)  # no bias: no broadcast copy before the product
        pooled = linear(per_point[..., :second].amax(dim=1).add_(b2), w3_pooled, b_lane)
        mixed = per_point[..., second:].add_(pooled.unsqueeze(1)).relu_()
        out[s : s + step] = linear(mixed, w4).amax(dim=1).add_(b4)
    return out
