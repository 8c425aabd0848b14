"""Building blocks shared by both models (names follow the paper's checkpoints)."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.constants import XY
from fmae_eval.models.constants import POSITION_CHANNELS
from fmae_eval.models.inference import batchnorm_affine, cached, chunk_rows, use_fast_path


def drop_path_rates(max_rate: float, depth: int) -> list[float]:
    """Stochastic-depth rates rising linearly from 0 to ``max_rate`` over ``depth`` blocks."""
    return [float(r) for r in torch.linspace(0.0, max_rate, depth)]


class DropPath(nn.Module):
    """Stochastic depth: in training, zero a sample's residual branch with probability ``rate``."""

    def __init__(self, rate: float = 0.0) -> None:
        super().__init__()
        self.rate = rate

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        mask = x.new_empty(shape).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"rate={self.rate:.3f}"


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class TransformerBlock(nn.Module):
    """Pre-norm Transformer block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.drop_path1 = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.drop_path2 = DropPath(drop_path)

    def forward(self, x: Tensor, key_padding_mask: Tensor) -> Tensor:
        """x: (B, T, dim); key_padding_mask: (B, T) bool, True = ignore that token as a key."""
        h = self.norm1(x)
        h = self.attn(h, h, h, key_padding_mask=key_padding_mask, need_weights=False)[0]
        x = x + self.drop_path1(h)
        return x + self.drop_path2(self.mlp(self.norm2(x)))


class LaneEmbedding(nn.Module):
    """Mini-PointNet: shared point MLP, max-pool, concat [global, per-point], MLP, max-pool."""

    def __init__(self, in_channels: int, out_dim: int, hidden_dims: tuple[int, int]) -> None:
        super().__init__()
        first, second = hidden_dims
        self.first_conv = nn.Sequential(
            nn.Conv1d(in_channels, first, 1),
            nn.BatchNorm1d(first),
            nn.ReLU(inplace=True),
            nn.Conv1d(first, second, 1),
        )
        self.second_conv = nn.Sequential(
            nn.Conv1d(2 * second, second, 1),
            nn.BatchNorm1d(second),
            nn.ReLU(inplace=True),
            nn.Conv1d(second, out_dim, 1),
        )

    def forward(self, points: Tensor) -> Tensor:
        """points: (rows, P, in_channels) -> (rows, out_dim)."""
        if use_fast_path(self) and self._folds_batchnorm():
            return self._forward_fast(points)
        num_points = points.shape[1]
        feat = self.first_conv(points.transpose(1, 2))  # (rows, second, P)
        pooled = feat.max(dim=2, keepdim=True).values
        feat = torch.cat([pooled.expand(-1, -1, num_points), feat], dim=1)
        return self.second_conv(feat).max(dim=2).values

    def _folds_batchnorm(self) -> bool:
        return all(m.track_running_stats and m.running_mean is not None
                   for m in (self.first_conv[1], self.second_conv[1]))

    def _fast_weights(self) -> tuple[Tensor, ...]:
        """The eval-mode PointNet as four affine maps (see ``_forward_fast``), folded in float64."""
        conv1, bn1, _, conv2 = self.first_conv
        conv3, bn2, _, conv4 = self.second_conv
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

    def _forward_fast(self, points: Tensor) -> Tensor:
        """Eval mode: BatchNorm folded; the pooled half of the second stage's first conv runs once
        per lane; its per-point half is composed with the first stage's last conv; biases that do
        not depend on the point are added per lane (the first stage's last bias after its max, as
        max(f + b) = max(f) + b, and the last conv's bias after the final max)."""
        w1, b1, w_point, b2, w3_pooled, b_lane, w4, b4 = cached(self, self._fast_weights)
        second = w3_pooled.shape[1]
        rows, num_points = points.shape[:2]
        out = points.new_empty(rows, w4.shape[0])
        step = chunk_rows(points, num_points * 2 * second)
        for s in range(0, rows, step):
            h = F.linear(points[s : s + step], w1, b1).relu_()
            per_point = torch.matmul(h, w_point.t())  # no bias: no broadcast copy before the product
            pooled = F.linear(per_point[..., :second].amax(dim=1).add_(b2), w3_pooled, b_lane)
            mixed = per_point[..., second:].add_(pooled.unsqueeze(1)).relu_()
            out[s : s + step] = torch.matmul(mixed, w4.t()).amax(dim=1).add_(b4)
        return out


def position_embedding(dim: int) -> nn.Sequential:
    """MLP over [center x, center y, cos a, sin a]; names ``0`` and ``2`` as in the checkpoints."""
    return nn.Sequential(nn.Linear(POSITION_CHANNELS, dim), nn.GELU(), nn.Linear(dim, dim))


def three_layer_mlp(dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, dim),
        nn.ReLU(),
        nn.Linear(dim, out_dim),
    )


class MultimodalDecoder(nn.Module):
    """Focal-agent head: one token -> ``num_modes`` mode tokens -> trajectories and logits."""

    def __init__(self, dim: int, num_modes: int, future_steps: int, hidden_dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.num_modes = num_modes
        self.future_steps = future_steps
        self.multimodal_proj = nn.Linear(dim, num_modes * dim)
        self.loc = three_layer_mlp(dim, hidden_dim, future_steps * XY)
        self.pi = three_layer_mlp(dim, hidden_dim, 1)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x: (B, dim) -> trajectories (B, modes, T, 2) and logits (B, modes)."""
        modes = self.multimodal_proj(x).view(-1, self.num_modes, self.dim)
        loc = self.loc(modes).view(-1, self.num_modes, self.future_steps, XY)
        return loc, self.pi(modes).squeeze(-1)


def dense_predictor(dim: int, hidden_dim: int, future_steps: int) -> nn.Sequential:
    """Single-mode head for the other agents."""
    return nn.Sequential(nn.Linear(dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, future_steps * XY))


def init_weights(module: nn.Module) -> None:
    """The paper's initialisation: xavier-uniform Linear weights, zero biases, unit LayerNorms.

    Use with ``model.apply``; convolutions, BatchNorm and attention input
    projections keep PyTorch's defaults.
    """
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
