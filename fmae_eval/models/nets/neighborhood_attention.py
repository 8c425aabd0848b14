"""1D neighbourhood attention with relative position bias, in plain PyTorch.

Semantics (NATTEN 0.14, dilation 1), for a sequence of length L >= k:
query i attends to the k keys j = s_i .. s_i + k - 1 with
s_i = clamp(i - k // 2, 0, L - k); the bias for key j is
rpb[head, (j - i) + (k - 1)], rpb having shape (heads, 2k - 1); queries are
scaled by head_dim ** -0.5 before the dot product. A sequence shorter than the
kernel is zero-padded at its end to length k and cropped again afterwards.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def neighborhood_indices(length: int, kernel_size: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Key indices (L, k) of every query's window and their bias indices (L, k).

    Needs ``length >= kernel_size``.
    """
    if length < kernel_size:
        raise ValueError(f"sequence length {length} is shorter than the kernel {kernel_size}")
    queries = torch.arange(length, device=device)
    start = (queries - kernel_size // 2).clamp(0, length - kernel_size)
    keys = start[:, None] + torch.arange(kernel_size, device=device)[None, :]
    bias = keys - queries[:, None] + (kernel_size - 1)
    return keys, bias


def neighborhood_attention_1d(q: Tensor, k: Tensor, v: Tensor, rpb: Tensor, kernel_size: int) -> Tensor:
    """softmax(q . k_window + rpb) @ v_window for each query.

    Args:
        q, k, v: (..., heads, L, head_dim); ``q`` already scaled.
        rpb: (heads, 2 * kernel_size - 1) relative position bias.
    Returns:
        (..., heads, L, head_dim).
    """
    length = q.shape[-2]
    keys, bias = neighborhood_indices(length, kernel_size, q.device)
    k_win = k[..., keys, :]  # (..., H, L, k, D)
    v_win = v[..., keys, :]
    logits = (q.unsqueeze(-2) @ k_win.transpose(-1, -2)).squeeze(-2)  # (..., H, L, k)
    logits = logits + rpb[:, bias]  # rpb[:, bias]: (H, L, k)
    weights = logits.softmax(dim=-1)
    return (weights.unsqueeze(-2) @ v_win).squeeze(-2)


class NeighborhoodAttention1D(nn.Module):
    """Multi-head neighbourhood self-attention over (rows, L, dim) sequences.

    Parameters ``qkv``, ``rpb`` and ``proj`` have the names and shapes of
    NATTEN's module, so the paper's checkpoints load unchanged.
    """

    def __init__(self, dim: int, num_heads: int, kernel_size: int) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"dim {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.kernel_size = kernel_size
        self.scale = self.head_dim**-0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.rpb = nn.Parameter(torch.zeros(num_heads, 2 * kernel_size - 1))
        nn.init.trunc_normal_(self.rpb, std=0.02, a=-2.0, b=2.0)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        """x: (rows, L, dim) -> (rows, L, dim)."""
        rows, length, dim = x.shape
        pad = max(0, self.kernel_size - length)
        if pad:
            x = F.pad(x, (0, 0, 0, pad))
        padded_length = length + pad
        qkv = self.qkv(x).reshape(rows, padded_length, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (rows, H, L, D)
        out = neighborhood_attention_1d(q * self.scale, k, v, self.rpb, self.kernel_size)
        out = out.transpose(1, 2).reshape(rows, padded_length, dim)
        if pad:
            out = out[:, :length]
        return self.proj(out)
