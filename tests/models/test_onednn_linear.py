"""The fast inference path's products (``fmae_eval.models.fast.inference.linear``, ``linear_add``,
``linear_act``): oneDNN's float32 product with the activation or sum fused, where it applies, and
torch's own everywhere else, the same values either way."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from fmae_eval.models.fast import inference
from fmae_eval.models.fast.inference import linear, linear_act, linear_add, uses_onednn

needs_onednn = pytest.mark.skipif(not inference._onednn_available(),
                                  reason="this torch build has no oneDNN linear (torch.ops.mkldnn._linear_pointwise)")
REFERENCE = {"none": lambda y: y, "relu": F.relu, "gelu": F.gelu}


def _inputs(shape=(5, 7, 24), out=40, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g, dtype=dtype)
    w = torch.randn(out, shape[-1], generator=g, dtype=dtype) / shape[-1] ** 0.5
    b = torch.randn(out, generator=g, dtype=dtype)
    return x, w, b


@needs_onednn
@pytest.mark.parametrize("activation", ["none", "relu", "gelu"])
@pytest.mark.parametrize("with_bias", [True, False])
def test_onednn_product_equals_torch(activation, with_bias):
    x, w, b = _inputs()
    b = b if with_bias else None
    with torch.no_grad():
        assert uses_onednn(x, w, b)
        expected = REFERENCE[activation](F.linear(x, w, b))
        got = linear(x, w, b, activation)
    assert got.shape == expected.shape == (5, 7, 40)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


@needs_onednn
def test_onednn_takes_strided_inputs_and_sums():
    """Transposed and sliced operands (views of the fast path's packed tensors) and the fused sum."""
    x, w, b = _inputs((24, 30), 40)
    x = x.t()  # (30, 24), not contiguous
    wide = torch.randn(40, 48)
    w = wide[:, ::2]  # (40, 24), strided
    other = torch.randn(30, 80)[:, 40:]  # (30, 40), a slice
    with torch.no_grad():
        torch.testing.assert_close(linear(x, w, b), F.linear(x, w, b), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(linear_add(x, w, b, other), F.linear(x, w, b) + other, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(linear_add(x, w, None, other), F.linear(x, w) + other, atol=1e-5, rtol=1e-5)


def test_torch_computes_what_onednn_does_not_take():
    """float64, autograd, autocast, no rows, one dimension, oneDNN turned off: torch's own product."""
    x, w, b = _inputs()
    cases = {
        "float64": (x.double(), w.double(), b.double()),
        "no rows": (x[:0], w, b),
        "one dimension": (x[0, 0], w, b),
    }
    with torch.no_grad():
        for name, (xi, wi, bi) in cases.items():
            assert not uses_onednn(xi, wi, bi), name
            torch.testing.assert_close(linear(xi, wi, bi, "gelu"), F.gelu(F.linear(xi, wi, bi)))
    w_grad = w.clone().requires_grad_()
    assert not uses_onednn(x, w_grad, b)
    out = linear(x, w_grad, b, "relu")
    out.sum().backward()  # a training step's products keep their gradients
    assert w_grad.grad is not None
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert not uses_onednn(x, w, b)
        assert linear(x, w, b).dtype == torch.bfloat16  # autocast's dtype, as F.linear under it
        assert linear_add(x, w, b, torch.zeros(5, 7, 40)).dtype == torch.float32  # a float32 residual's sum
    previous = inference.ONEDNN
    try:
        inference.ONEDNN = False
        with torch.no_grad():
            assert not uses_onednn(x, w, b)
    finally:
        inference.ONEDNN = previous


@pytest.mark.parametrize("act, name", [(nn.ReLU(), "relu"), (nn.GELU(), "gelu"),
                                       (nn.GELU(approximate="tanh"), None), (nn.Tanh(), None)])
def test_linear_act_fuses_only_what_it_knows(act, name):
    assert inference.activation_name(act) == name
    fc = nn.Linear(24, 40)
    x, _, _ = _inputs()
    with torch.no_grad():
        torch.testing.assert_close(linear_act(fc, act, x), act(fc(x)), atol=1e-5, rtol=1e-5)


@needs_onednn
@pytest.mark.parametrize("activation", ["none", "relu", "gelu"])
def test_onednn_product_keeps_torchs_gradients(activation):
    """Under autograd (the fast training step): the same values and gradients as ``F.linear``, for a
    3-d input, a weight that is a strided view of a parameter and a product changed in place after."""
    x, w, b = _inputs()
    conv = torch.randn(40, 24, 1)  # a Conv1d weight, read as w[:, :, 0] by the lane embedding
    grads = []
    for product in (linear, lambda x_, w_, b_, a: REFERENCE[a](F.linear(x_, w_, b_))):
        xi, ci, bi = (t.clone().requires_grad_() for t in (x, conv, b))
        out = product(xi, ci[:, :, 0], bi, activation)
        out = out.add_(1.0) if activation == "none" else out  # in place, as the lane embedding does
        (out * torch.linspace(-1, 1, 40)).sum().backward()
        grads.append((out.detach(), xi.grad, ci.grad, bi.grad))
    for got, expected in zip(*grads):
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


@needs_onednn
def test_the_fast_training_step_takes_onednns_products(monkeypatch):
    from fmae_eval.models import ForecastModel, collate
    from fmae_eval.models.fast import training_forward
    from trainers.losses import forecast_loss

    from .helpers import TINY_FORECAST, random_sample

    calls = []
    product = inference._OneDnnLinear

    class Counting(product):
        @staticmethod
        def forward(ctx, x, weight, bias):
            calls.append(tuple(x.shape))
            return product.forward(ctx, x, weight, bias)

    monkeypatch.setattr(inference, "_OneDnnLinear", Counting)
    g = torch.Generator().manual_seed(3)
    batch = collate([random_sample(n, m, g, f"s{i}") for i, (n, m) in enumerate([(3, 4), (5, 2)])])
    model = ForecastModel(TINY_FORECAST).train()
    forecast_loss(training_forward(model)(batch), batch)["loss"].backward()
    assert len(calls) > 10  # the embeddings', blocks' and heads' products
    assert all(p.grad is not None for p in model.lane_embed.parameters())


@pytest.mark.parametrize("grad", [False, True], ids=["inference", "autograd"])
def test_sequential_runs_the_models_mlps_with_the_sum_fused(grad):
    from fmae_eval.models.fast.inference import sequential
    from fmae_eval.models.nets.layers import Mlp, position_embedding

    torch.manual_seed(0)
    x, other = torch.randn(5, 7, 4), torch.randn(5, 7, 24)
    mlp = Mlp(4, 16)
    mlp.fc2 = nn.Linear(16, 24)
    modules = [position_embedding(24), nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Dropout(0.0), nn.Linear(16, 24)),
               nn.Linear(4, 24), nn.Sequential(nn.Linear(4, 24), nn.ReLU()), mlp, nn.ConstantPad1d((0, 20), 1.0)]
    for module in modules:
        with torch.set_grad_enabled(grad):
            expected = module(x)
            got, got_sum = sequential(module, x), sequential(module, x, add=other)
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(got_sum, expected + other, atol=1e-5, rtol=1e-5)
        if grad and any(True for _ in module.parameters()):  # the pad has none
            got_sum.sum().backward()
            assert all(p.grad is not None for p in module.parameters())


def test_canonical_row_counts():
    """At most 7 rows more below 256, at most 1/16 more above, and 16 counts per octave there."""
    for count in range(1, 5000):
        rows = inference.canonical_rows(count)
        assert count <= rows <= (count + 7 if count < 256 else count * 17 / 16), count
        assert inference.canonical_rows(rows) == rows
    assert len({inference.canonical_rows(c) for c in range(1025, 2049)}) == 16  # 1088, 1152, ..., 2048


@needs_onednn
@pytest.mark.parametrize("kind", ["none", "relu", "gelu", "add"])
def test_padded_products_are_the_products_own(monkeypatch, kind):
    """A row count seen for the first time runs padded to a canonical one; the real rows come out
    bit-equal to the unpadded product's, and a shape asked for often runs as it is."""
    x, w, b = _inputs((3, 67, 24), 40)  # 201 rows: canonical 208
    other = torch.randn(3, 67, 40)
    padded = []
    monkeypatch.setattr(inference, "_SEEN_SHAPES", {})
    monkeypatch.setattr(inference, "_padded", lambda t, rows: padded.append(rows) or _zero_padded(t, rows))

    def product():
        if kind == "add":
            return linear_add(x, w, b, other)
        return linear(x, w, b, kind)

    with torch.no_grad():
        if kind == "add":
            exact = torch.ops.mkldnn._linear_pointwise.binary(x, other, w, b, "add")
        else:
            exact = torch.ops.mkldnn._linear_pointwise(x, w, b, kind, [], "none" if kind == "gelu" else "")
        outs = [product() for _ in range(inference._OFTEN + 2)]
    assert padded == [208] * inference._OFTEN  # then it runs as it is
    for out in outs:
        assert out.shape == exact.shape == (3, 67, 40)
        assert torch.equal(out, exact)
    outs[0].add_(1.0)  # an ordinary tensor to the caller (a view of the padded product's rows)
    assert torch.equal(outs[0], exact + 1.0)


def _zero_padded(t, rows):
    flat = t.reshape(-1, t.shape[-1])
    return torch.cat([flat, flat.new_zeros(rows - flat.shape[0], flat.shape[1])])


@needs_onednn
def test_changing_row_counts_reuse_onednns_primitives(tmp_path):
    """A hundred row counts, as a forward's change from batch to batch, make oneDNN create a handful of
    primitives (one per canonical count), not a hundred (read from its verbose log)."""
    import subprocess
    import sys

    code = ("import torch\n"
            "from fmae_eval.models.fast.inference import linear\n"
            "w = torch.randn(96, 32)\n"
            "with torch.no_grad():\n"
            "    for rows in range(1000, 1100):\n"
            "        linear(torch.randn(rows, 32), w, None, 'relu')\n")
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith(("ONEDNN_", "DNNL_"))}
    env["ONEDNN_VERBOSE"] = "profile_create"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    created = [line for line in done.stdout.splitlines() if "create:cache_miss" in line and "ic32oc96" in line]
    assert 1 <= len(created) <= 5, created  # 1000..1099 rows -> 1024, 1056, 1088, 1120
