"""The fast eval path of the Transformer encoder: real tokens only, packed.

In the reference every scenario is padded to N_max agents + M_max lanes; padded
tokens are computed by every block and then ignored (they are masked as keys
and their outputs are never read). Here the per-token work (LayerNorm,
projections, MLP) runs on the real tokens packed into one (tokens, dim)
matrix; only attention sees a padded layout, one row per scenario as wide as
its largest real token count, with the padded keys masked. A block may also be
asked for the outputs of some tokens only (``queries``): then queries,
projection and MLP run just for those, keys and values for all.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.models.fast.inference import chunk_rows, linear, linear_add, matmul_dtype, sequential, uses_onednn
from fmae_eval.models.nets.layers import TransformerBlock


@dataclass(frozen=True)
class PackedLayout:
    """Where each packed token (``valid.nonzero()`` order) sits in the padded attention layout."""

    batch: int
    width: int  # slots per scenario: its largest real token count
    scenario: Tensor  # (tokens,) long scenario of each packed token
    rank: Tensor  # (tokens,) long position among its scenario's real tokens
    key_mask: Tensor  # (batch, 1, 1, width) bool, True = a real key


def pack(valid: Tensor) -> PackedLayout:
    """Layout of the True entries of ``valid`` (B, T), kept in order within each scenario."""
    counts = valid.sum(dim=1)
    width = max(1, int(counts.max())) if valid.numel() else 1
    scenario, column = valid.nonzero(as_tuple=True)
    rank = (valid.cumsum(dim=1) - 1)[scenario, column]
    key_mask = torch.arange(width, device=valid.device)[None, :] < counts[:, None]
    return PackedLayout(valid.shape[0], width, scenario, rank, key_mask[:, None, None, :])


def supports_fast_path(block: TransformerBlock) -> bool:
    """Whether the fast path computes the block's attention: nn.MultiheadAttention, batch first, packed qkv, bias."""
    attn = block.attn
    return (
        isinstance(attn, nn.MultiheadAttention)
        and attn.batch_first
        and attn._qkv_same_embed_dim
        and attn.in_proj_bias is not None
        and attn.bias_k is None
        and not attn.add_zero_attn
    )


def _project_into_layout(x: Tensor, norm: nn.Module, weight: Tensor, bias: Tensor, rows: Tensor | None,
                         layout: PackedLayout, width: int) -> Tensor:
    """linear(norm(x[rows])) scattered to (B, width, out) zero-padded slots; in cache-sized chunks."""
    slots = layout.scenario * width + layout.rank
    count = slots.shape[0]
    out = x.new_empty(layout.batch * width, weight.shape[0], dtype=matmul_dtype(x))  # autocast: bfloat16
    dense = rows is None and count == layout.batch * width  # no padding: slot i is packed token i
    if not dense and count < layout.batch * width:
        # padded keys must be finite: a softmax weight of 0 times garbage could be NaN
        unused = torch.ones(layout.batch * width, dtype=torch.bool, device=x.device)
        unused[slots] = False
        out[unused] = 0.0
    step = chunk_rows(x, 2 * weight.shape[0])
    for s in range(0, count, step):
        part = norm(x[s : s + step] if rows is None else x[rows[s : s + step]])
        if dense and out.dtype == part.dtype == weight.dtype and not uses_onednn(part, weight, bias):
            torch.addmm(bias, part, weight.t(), out=out[s : s + step])  # autocast casts no out= operands
        elif dense:
            out[s : s + step] = linear(part, weight, bias)
        else:
            out.index_copy_(0, slots[s : s + step], linear(part, weight, bias))
    return out.view(layout.batch, width, weight.shape[0])


def block_fast(
    block: TransformerBlock,
    x: Tensor,
    layout: PackedLayout,
    queries: Tensor | None = None,
    query_layout: PackedLayout | None = None,
) -> Tensor:
    """``block`` over packed tokens ``x`` (tokens, dim) in eval mode.

    ``queries`` (long, into ``x``) with ``query_layout`` (their ranks must be the
    same as in ``layout``'s scenarios, e.g. a prefix of each scenario's tokens)
    restrict the output to those tokens; otherwise every token is returned.
    """
    attn = block.attn
    dim, heads = attn.embed_dim, attn.num_heads
    head_dim = dim // heads
    weight, bias = attn.in_proj_weight, attn.in_proj_bias
    if queries is None:
        qkv = _project_into_layout(x, block.norm1, weight, bias, None, layout, layout.width)
        q, k, v = qkv.unflatten(-1, (3, heads, head_dim)).permute(2, 0, 3, 1, 4).unbind(0)
        query_layout = layout
    else:
        assert query_layout is not None
        kv = _project_into_layout(x, block.norm1, weight[dim:], bias[dim:], None, layout, layout.width)
        k, v = kv.unflatten(-1, (2, heads, head_dim)).permute(2, 0, 3, 1, 4).unbind(0)
        q = _project_into_layout(x, block.norm1, weight[:dim], bias[:dim], queries, query_layout, query_layout.width)
        q = q.unflatten(-1, (heads, head_dim)).transpose(1, 2)
    key_mask = None if bool(layout.key_mask.all()) else layout.key_mask
    mixed = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)  # (B, heads, q_width, head_dim)
    mixed = mixed.transpose(1, 2)  # (B, q_width, heads, head_dim), a view
    count = query_layout.rank.shape[0]
    out = x.new_empty(count, dim)
    step = chunk_rows(x, 2 * block.mlp.fc1.out_features)  # keeps the hidden activations in cache
    for s in range(0, count, step):
        e = min(count, s + step)
        part = mixed[query_layout.scenario[s:e], query_layout.rank[s:e]].reshape(e - s, dim)
        residual = x[s:e] if queries is None else x[queries[s:e]]
        part = linear_add(part, attn.out_proj.weight, attn.out_proj.bias, residual)  # under autocast: a float32
        # residual, as the reference's
        out[s:e] = sequential(block.mlp, block.norm2(part), add=part)
    return out
