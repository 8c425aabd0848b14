"""Neighbourhood attention against a per-query brute-force loop (NATTEN 0.14 semantics)."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from fmae_eval.models.nets.neighborhood_attention import (
    NeighborhoodAttention1D,
    neighborhood_attention_1d,
    neighborhood_indices,
)


def brute_force(q, k, v, rpb, kernel_size):
    """q, k, v: (B, H, L, D), q pre-scaled. One query at a time, straight from the definition."""
    length = q.shape[-2]
    outputs = []
    for i in range(length):
        start = min(max(i - kernel_size // 2, 0), length - kernel_size)
        keys = list(range(start, start + kernel_size))
        logits = torch.stack(
            [(q[..., i, :] * k[..., j, :]).sum(-1) + rpb[:, j - i + kernel_size - 1] for j in keys], dim=-1
        )
        weights = logits.softmax(dim=-1)
        outputs.append(sum(weights[..., a, None] * v[..., j, :] for a, j in enumerate(keys)))
    return torch.stack(outputs, dim=-2)


def brute_force_module(module: NeighborhoodAttention1D, x):
    """The module's computation written out: zero-pad short sequences, qkv, NA, proj."""
    rows, length, dim = x.shape
    heads, head_dim, kernel = module.num_heads, module.head_dim, module.kernel_size
    padded = F.pad(x, (0, 0, 0, max(0, kernel - length)))
    qkv = padded @ module.qkv.weight.T + module.qkv.bias
    q, k, v = (qkv[..., s * dim : (s + 1) * dim] for s in range(3))
    split = lambda t: t.reshape(rows, -1, heads, head_dim).transpose(1, 2)  # noqa: E731
    out = brute_force(split(q) * head_dim**-0.5, split(k), split(v), module.rpb, kernel)
    out = out.transpose(1, 2).reshape(rows, -1, dim)[:, :length]
    return out @ module.proj.weight.T + module.proj.bias


def test_window_edges_worked_by_hand():
    keys, bias = neighborhood_indices(5, 3)
    assert keys.tolist() == [[0, 1, 2], [0, 1, 2], [1, 2, 3], [2, 3, 4], [2, 3, 4]]
    # bias index = (j - i) + (k - 1)
    assert bias.tolist() == [[2, 3, 4], [1, 2, 3], [1, 2, 3], [1, 2, 3], [0, 1, 2]]
    keys, bias = neighborhood_indices(5, 5)
    assert keys.tolist() == [[0, 1, 2, 3, 4]] * 5
    assert bias[0].tolist() == [4, 5, 6, 7, 8] and bias[4].tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError):
        neighborhood_indices(2, 3)


@pytest.mark.parametrize("length,kernel", [(3, 3), (4, 3), (7, 3), (13, 5), (5, 5), (9, 7), (25, 3), (50, 3)])
def test_functional_matches_brute_force(length, kernel):
    g = torch.Generator().manual_seed(length * 10 + kernel)
    q, k, v = (torch.randn(2, 3, length, 4, generator=g, dtype=torch.float64) for _ in range(3))
    rpb = torch.randn(3, 2 * kernel - 1, generator=g, dtype=torch.float64)
    torch.testing.assert_close(neighborhood_attention_1d(q, k, v, rpb, kernel), brute_force(q, k, v, rpb, kernel))


def test_bias_only_attention_at_edges():
    """With q = 0 the weights are softmax of the bias entries each query sees."""
    length, kernel = 6, 3
    rpb = torch.arange(2 * kernel - 1, dtype=torch.float64).unsqueeze(0)  # (1 head, 5)
    q = torch.zeros(1, 1, length, 1, dtype=torch.float64)
    k = torch.zeros_like(q)
    v = torch.arange(length, dtype=torch.float64).view(1, 1, length, 1)
    out = neighborhood_attention_1d(q, k, v, rpb, kernel).flatten()
    first = torch.softmax(torch.tensor([2.0, 3.0, 4.0], dtype=torch.float64), 0) @ torch.tensor([0.0, 1, 2], dtype=torch.float64)
    last = torch.softmax(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64), 0) @ torch.tensor([3.0, 4, 5], dtype=torch.float64)
    torch.testing.assert_close(out[0], first)
    torch.testing.assert_close(out[-1], last)


@pytest.mark.parametrize("length,kernel,heads", [(1, 3, 1), (2, 3, 2), (3, 3, 2), (4, 5, 2), (13, 5, 4), (50, 3, 2)])
def test_module_matches_brute_force_including_short_sequences(length, kernel, heads):
    torch.manual_seed(length + kernel)
    module = NeighborhoodAttention1D(8, heads, kernel).double()
    with torch.no_grad():
        module.rpb.normal_()  # make the bias matter
    x = torch.randn(3, length, 8, dtype=torch.float64)
    torch.testing.assert_close(module(x), brute_force_module(module, x))


def test_gradients_match_brute_force():
    g = torch.Generator().manual_seed(3)
    length, kernel = 9, 5
    inputs = [torch.randn(2, 2, length, 3, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    rpb = torch.randn(2, 2 * kernel - 1, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 2, length, 3, generator=g, dtype=torch.float64)
    leaves = [*inputs, rpb]
    fast = torch.autograd.grad((neighborhood_attention_1d(*inputs, rpb, kernel) * weight).sum(), leaves)
    slow = torch.autograd.grad((brute_force(*inputs, rpb, kernel) * weight).sum(), leaves)
    for a, b in zip(fast, slow):
        torch.testing.assert_close(a, b)



def test_gradcheck_at_the_edges():
    g = torch.Generator().manual_seed(4)
    length, kernel = 5, 3
    leaves = [torch.randn(1, 1, length, 2, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    leaves.append(torch.randn(1, 2 * kernel - 1, generator=g, dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(lambda q, k, v, r: neighborhood_attention_1d(q, k, v, r, kernel), tuple(leaves))


def test_module_backward_on_cpu():
    module = NeighborhoodAttention1D(8, 2, 3)
    x = torch.randn(4, 10, 8, requires_grad=True)
    module(x).square().sum().backward()
    assert x.grad is not None and module.rpb.grad is not None and module.qkv.weight.grad is not None
    assert torch.isfinite(module.rpb.grad).all() and module.rpb.grad.abs().sum() > 0
