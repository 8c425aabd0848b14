"""Agent time-series embedding: a feature pyramid of 1D neighbourhood-attention blocks.

Per level: NA blocks, a LayerNorm on the level's output, then (except the last
level) a stride-2 convolution with LayerNorm to the next level. Lateral
convolutions bring every level to the output width; from the coarsest level
down, each is linearly upsampled and added to the next finer one; a final
convolution runs over the finest level and its last time step is the embedding.
"""

from __future__ import annotations

from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.models.config import AgentEmbeddingConfig
from fmae_eval.models.nets.layers import DropPath, Mlp, drop_path_rates
from fmae_eval.models.nets.neighborhood_attention import NeighborhoodAttention1D

CONV_KERNEL = 3  # temporal kernel of the tokenizer, downsampler and pyramid convolutions
CONV_PADDING = CONV_KERNEL // 2
DOWNSAMPLE_STRIDE = 2


class ConvTokenizer(nn.Module):
    """Per-step input channels -> level-0 tokens, by a temporal convolution."""

    def __init__(self, in_channels: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv1d(in_channels, dim, CONV_KERNEL, padding=CONV_PADDING)

    def forward(self, x: Tensor) -> Tensor:
        """x: (rows, L, in_channels) -> (rows, L, dim)."""
        return self.proj(x.transpose(1, 2)).transpose(1, 2)


class ConvDownsampler(nn.Module):
    """Halve the sequence (stride-2 convolution, no bias) and widen to ``out_dim``, then LayerNorm."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.reduction = nn.Conv1d(
            dim, out_dim, CONV_KERNEL, stride=DOWNSAMPLE_STRIDE, padding=CONV_PADDING, bias=False
        )
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, x: Tensor) -> Tensor:
        """x: (rows, L, dim) -> (rows, ceil(L / 2), out_dim)."""
        return self.norm(self.reduction(x.transpose(1, 2)).transpose(1, 2))


class NALayer(nn.Module):
    """Pre-norm block with neighbourhood attention and an MLP."""

    def __init__(self, dim: int, num_heads: int, kernel_size: int, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = NeighborhoodAttention1D(dim, num_heads, kernel_size)
        self.drop_path = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        """x: (rows, L, dim) -> (rows, L, dim): attention then MLP, each residual with drop path."""
        x = x + self.drop_path(self.attn(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class NALevel(nn.Module):
    """One pyramid level: NA blocks, then an optional downsampler to the next level."""

    def __init__(
        self,
        dim: int,
        depth: int,
        num_heads: int,
        kernel_size: int,
        mlp_ratio: float,
        drop_paths: list[float],
        next_dim: int | None,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            NALayer(dim, num_heads, kernel_size, mlp_ratio, drop_paths[i]) for i in range(depth)
        )
        self.downsample = None if next_dim is None else ConvDownsampler(dim, next_dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Returns (input of the next level, this level's output)."""
        for block in self.blocks:
            x = block(x)
        return (x if self.downsample is None else self.downsample(x)), x


class AgentEmbedding(nn.Module):
    """(rows, L, in_channels) per-step features -> (rows, out_dim) at the last step."""

    def __init__(self, in_channels: int, out_dim: int, config: AgentEmbeddingConfig, drop_path: float) -> None:
        super().__init__()
        dims = config.dims
        num_levels = len(dims)
        rates = drop_path_rates(drop_path, sum(config.depths))
        self.embed = ConvTokenizer(in_channels, dims[0])
        self.levels = nn.ModuleList()
        first = 0
        for i in range(num_levels):
            depth = config.depths[i]
            self.levels.append(
                NALevel(
                    dims[i],
                    depth,
                    config.num_heads[i],
                    config.kernel_sizes[i],
                    config.mlp_ratio,
                    rates[first : first + depth],
                    dims[i + 1] if i + 1 < num_levels else None,
                )
            )
            first += depth
        for i, dim in enumerate(dims):
            self.add_module(f"norm{i}", nn.LayerNorm(dim))
        self.lateral_convs = nn.ModuleList(
            nn.Conv1d(dim, out_dim, CONV_KERNEL, padding=CONV_PADDING) for dim in dims
        )
        self.fpn_conv = nn.Conv1d(out_dim, out_dim, CONV_KERNEL, padding=CONV_PADDING)

    def level_norm(self, i: int) -> nn.LayerNorm:
        """The LayerNorm on level `i`'s output (`norm{i}`, the checkpoints' name)."""
        return getattr(self, f"norm{i}")

    def forward(self, x: Tensor) -> Tensor:
        """x: (rows, L, in_channels) -> (rows, out_dim), the pyramid's output at the last step."""
        x = self.embed(x)
        laterals = []
        for i, level in enumerate(self.levels):
            x, level_out = level(x)
            laterals.append(self.lateral_convs[i](self.level_norm(i)(level_out).transpose(1, 2)))
        for i in range(len(laterals) - 1, 0, -1):
            finer = laterals[i - 1]
            upsampled = F.interpolate(laterals[i], size=finer.shape[-1], mode="linear", align_corners=False)
            laterals[i - 1] = finer + upsampled
        return self.fpn_conv(laterals[0])[..., -1]
