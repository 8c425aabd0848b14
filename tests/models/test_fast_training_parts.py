"""The fast training path's fused BatchNorm + ReLU over real rows and constant (padded) rows
(``train_embeddings.batchnorm_relu_train``) against torch's own train-mode BatchNorm1d over every row,
the constant ones written out: outputs, running statistics and every gradient."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from fmae_eval.models.fast.train_embeddings import batchnorm_relu_train


def _case(rows: int, count: int, dtype: torch.dtype):
    g = torch.Generator().manual_seed(rows * 31 + count)
    channels = 6
    x = (torch.randn(rows, channels, generator=g, dtype=dtype) * 3 + 5).requires_grad_()
    constant = torch.randn(channels, generator=g, dtype=dtype).requires_grad_()
    upstream = torch.randn(rows, channels, generator=g, dtype=dtype)
    upstream_constant = torch.randn(channels, generator=g, dtype=dtype)
    bn = nn.BatchNorm1d(channels).to(dtype)
    with torch.no_grad():
        bn.weight.copy_(torch.rand(channels, generator=g, dtype=dtype) + 0.5)
        bn.bias.copy_(torch.randn(channels, generator=g, dtype=dtype))
        bn.running_mean.copy_(torch.randn(channels, generator=g, dtype=dtype))
    return x, constant, upstream, upstream_constant, bn


def _gradients(loss, tensors):
    return torch.autograd.grad(loss, tensors)


@pytest.mark.parametrize(("rows", "count"), [(40, 25), (3, 200), (0, 7)])
def test_fused_batchnorm_relu_is_torchs_batchnorm_over_every_row(rows: int, count: int) -> None:
    x, constant, upstream, upstream_constant, bn = _case(rows, count, torch.float64)
    reference_bn = nn.BatchNorm1d(bn.num_features).double()
    reference_bn.load_state_dict(bn.state_dict())

    out, out_constant = batchnorm_relu_train(bn, x, constant, count)
    # each of the ``count`` constant rows gets the same upstream gradient: their sum reaches the one vector
    loss = (out * upstream).sum() + count * (out_constant * upstream_constant).sum()
    fast = _gradients(loss, [x, constant, bn.weight, bn.bias])

    every_row = torch.cat([x, constant.expand(count, -1)])
    expected = reference_bn(every_row).relu()
    expected_loss = (expected[:rows] * upstream).sum() + (expected[rows:] * upstream_constant).sum()
    exact = _gradients(expected_loss, [x, constant, reference_bn.weight, reference_bn.bias])

    torch.testing.assert_close(out, expected[:rows], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out_constant, expected[rows], rtol=1e-12, atol=1e-12)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(bn, name), getattr(reference_bn, name), rtol=1e-12, atol=1e-12)
    for name, a, b in zip(("x", "constant", "weight", "bias"), fast, exact):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=f"gradient of {name}")

