"""Building blocks shared by both models (names follow the paper's checkpoints)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fmae_eval.constants import XY
from fmae_eval.models.constants import POSITION_CHANNELS


def drop_path_rates(max_rate: float, depth: int) -> list[float]:
    """Stochastic-depth rates rising linearly from 0 to ``max_rate`` over ``depth`` blocks."""
    return [float(r) for r in torch.linspace(0.0, max_rate, depth, device="cpu")]  # cpu: also under a meta device


class DropPath(nn.Module):
    """Stochastic depth: in training, zero a sample's residual branch with probability ``rate``."""

    def __init__(self, rate: float = 0.0) -> None:
        super().__init__()
        self.rate = rate

    def forward(self, x: Tensor) -> Tensor:
        """In training, each sample zeroed with probability `rate`, the kept ones scaled by 1 / (1 - rate); else `x`."""
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        mask = x.new_empty(shape).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        """The drop rate, for the module's repr."""
        return f"rate={self.rate:.3f}"


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        """x: (..., dim) -> (..., dim)."""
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
        """x: (B, T, dim); key_padding_mask: (B, T) bool, True = ignore that token as a key, or float,
        added to the attention scores of each key (as ``nn.MultiheadAttention`` does)."""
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
        num_points = points.shape[1]
        feat = self.first_conv(points.transpose(1, 2))  # (rows, second, P)
        pooled = feat.max(dim=2, keepdim=True).values
        feat = torch.cat([pooled.expand(-1, -1, num_points), feat], dim=1)
        return self.second_conv(feat).max(dim=2).values


def position_embedding(dim: int) -> nn.Sequential:
    """MLP over [center x, center y, cos a, sin a]; names ``0`` and ``2`` as in the checkpoints."""
    return nn.Sequential(nn.Linear(POSITION_CHANNELS, dim), nn.GELU(), nn.Linear(dim, dim))


def three_layer_mlp(dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    """Linear(dim, hidden) -> ReLU -> Linear(hidden, dim) -> ReLU -> Linear(dim, out_dim)."""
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
