"""Shared machinery of the fast inference path (eval mode without autograd).

The models' modules hold only their reference computation (the paper's, used for
training and evaluation). ``fmae_eval.models.fast.fast_forecast.fast_forecaster(model)`` is the
one way to the fast path: it computes the same function of the same parameters,
rewritten exactly (work whose result is never read is skipped, linear maps are
composed, eval-mode BatchNorm is folded into the adjacent convolution), with the
parts in ``agent_inference``, ``lane_inference`` and ``encoder_inference``. Outputs
agree with the reference up to float rounding (tests/models/test_inference.py checks 1e-5).

Derived weights are built once (in float64, then cast) and cached beside the
module, keyed by the identity and version counter of every parameter and
buffer, so ``load_state_dict``, an optimiser step or ``.to()`` rebuild them.
"""

from __future__ import annotations

import os
from itertools import chain
from typing import Any, Callable, TypeVar

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.models.nets.layers import Mlp

T = TypeVar("T")

CPU_CHUNK_ELEMENTS = 1 << 19  # floats per thread in a chunk's largest activation: about a core's L2 cache
_CACHE_ATTR = "_fmae_inference_cache"


def _tensor_key(t: Tensor) -> tuple[Any, ...] | None:
    if t.is_inference():
        return None  # no version counter: cannot tell an in-place change, so never cache
    return (id(t), t.data_ptr(), t._version, t.dtype, t.device, tuple(t.shape))


def cached(module: nn.Module, build: Callable[[], T]) -> T:
    """``build()`` (run without autograd), cached on ``module`` until a parameter or buffer changes."""
    keys = [_tensor_key(t) for t in chain(module.parameters(), module.buffers())]
    key = None if any(k is None for k in keys) else tuple(keys)
    entry = module.__dict__.get(_CACHE_ATTR)
    if key is not None and entry is not None and entry[0] == key:
        return entry[1]
    with torch.inference_mode(False), torch.no_grad():
        value = build()
    if key is not None:
        module.__dict__[_CACHE_ATTR] = (key, value)
    return value


def forget_derived(model: nn.Module) -> None:
    """Drops the derived weights ``cached`` holds for ``model`` and its submodules, so the next call builds
    them from the parameters as they are. Needed after a change the cache's key cannot see: torch's fused
    AdamW (``fused=True``, what the trainers step with) updates the parameters in place without bumping their
    version counters, so a cache kept across a training step would give the weights of before it (the
    trainers' optimizer calls this after each step: ``trainers.optim.build_optimizer``)."""
    for module in model.modules():
        module.__dict__.pop(_CACHE_ATTR, None)


def chunk_rows(x: Tensor, elements_per_row: int) -> int:
    """Rows per chunk: a cache-sized chunk on the CPU, everything at once elsewhere."""
    if x.device.type != "cpu":
        return max(1, x.shape[0])
    return max(1, CPU_CHUNK_ELEMENTS * torch.get_num_threads() // max(1, elements_per_row))


def conv_weight_as_linear(weight: Tensor) -> Tensor:
    """Conv1d weight (out, in, k) -> (out, k * in): a linear map over k consecutive (rows, in) steps."""
    return weight.permute(0, 2, 1).reshape(weight.shape[0], -1).contiguous()


def conv1d_channels_last(
    x: Tensor, x_start: int, length: int, weight: Tensor, bias: Tensor | None,
    stride: int, padding: int, out_start: int, out_stop: int,
) -> Tensor:
    """Output positions [out_start, out_stop) of a Conv1d over a (rows, L, C) sequence.

    ``x`` holds the input's absolute positions [x_start, length) (at least all
    those the requested outputs read); positions outside [0, length) are zeros
    as in the convolution's padding. ``weight`` is ``conv_weight_as_linear``
    of the Conv1d weight. Returns (rows, out_stop - out_start, out).
    """
    kernel = weight.shape[1] // x.shape[-1]
    first = stride * out_start - padding  # absolute input position of the first tap
    last = stride * (out_stop - 1) - padding + kernel  # one past the last tap
    if 0 <= first < x_start:
        raise ValueError(f"input from position {x_start} cannot give output {out_start}")
    lo, hi = max(first, x_start), min(last, length)
    window = x[:, lo - x_start : hi - x_start]
    pad_left, pad_right = lo - first, last - hi
    if pad_left or pad_right:
        window = F.pad(window, (0, 0, pad_left, pad_right))
    cols = window.unfold(1, kernel, stride).transpose(-1, -2)  # (rows, out, k, C): steps stay contiguous
    # a copy (the windows overlap), so that the linear is one matrix product
    return linear(cols.reshape(*cols.shape[:2], -1).contiguous(), weight, bias)


def _onednn_available() -> bool:
    try:
        return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    except (AttributeError, RuntimeError):
        return False


# oneDNN's own float32 matrix products on the CPU, where torch's build has them (it does by default):
# they pick their kernels by the instructions the CPU has, where torch's float32 products go to MKL,
# which on AMD CPUs runs its AVX2 kernels even when AVX-512 is there (2.1-2.3x slower on this
# project's AMD EPYC machines: docs/performance.md). FMAE_ONEDNN=0 turns them off.
ONEDNN = _onednn_available() and os.environ.get("FMAE_ONEDNN", "1") != "0"
_ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "none": lambda y: y, "relu": lambda y: y.relu_(), "gelu": F.gelu,  # in place on a fresh product
}


def _onednn_operands(x: Tensor, weight: Tensor, bias: Tensor | None) -> bool:
    """float32 on the CPU, outside autocast, at least one row: what oneDNN's product takes."""
    return (
        ONEDNN
        and x.device.type == "cpu"
        and x.dtype == weight.dtype == torch.float32
        and (bias is None or bias.dtype == torch.float32)
        and x.dim() >= 2
        and x.numel() > 0
        and not torch.is_autocast_enabled("cpu")
    )


def _needs_grad(*tensors: Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def uses_onednn(x: Tensor, weight: Tensor, bias: Tensor | None) -> bool:
    """Whether ``linear`` runs oneDNN's product with its activation or sum fused: its operands are
    oneDNN's (``_onednn_operands``) and no gradient is asked of them."""
    return _onednn_operands(x, weight, bias) and not _needs_grad(x, weight, bias)


class _OneDnnLinear(torch.autograd.Function):
    """``F.linear`` with autograd, its forward product and the input's gradient through oneDNN; the
    weight's gradient (a reduction over the rows, where oneDNN is no faster here) through torch."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.with_bias = bias is not None
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        grad = grad if grad.stride(-1) == 1 else grad.contiguous()  # no zero-stride rows for oneDNN
        rows = grad.reshape(-1, grad.shape[-1])
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.mkldnn._linear_pointwise(grad, weight.t(), None, "none", [], "")
        if ctx.needs_input_grad[1]:
            grad_w = rows.t().mm(x.reshape(-1, x.shape[-1]))
        if ctx.with_bias and ctx.needs_input_grad[2]:
            grad_b = rows.sum(dim=0)
        return grad_x, grad_w, grad_b


# oneDNN creates (and compiles) a primitive for each exact shape of a product, about 0.5 ms each, and
# keeps the last ONEDNN_PRIMITIVE_CACHE_CAPACITY of them. A forward's row counts change from batch to
# batch (the last chunk of each chunked loop, every product over all tokens), so without care every
# batch of `fmae predict` paid some forty new primitives (10-20 % of its time; docs/performance.md).
# A shape asked for often runs as it is (it recurs: a full chunk, every batch); the others run on their
# rows padded with zeros to a canonical count, one of 16 per octave (at most 1/16 more rows), whose
# primitives recur across batches. Rows are independent in a product, so the real rows' outputs are the
# product's own.
_SEEN_SHAPES: dict[tuple[Any, ...], int] = {}
_OFTEN = 8  # uses of a shape after which it runs unpadded (a batch's last chunk recurs once per block)
_SEEN_LIMIT = 16_384  # forgotten all at once beyond this many (a bounded memory, never a wrong result)
PRIMITIVE_CACHE_CAPACITY = 4096  # oneDNN's default (1024) is less than the canonical shapes a long run uses
# read by oneDNN when it creates its first primitive in the process; a value the user set stays
os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", str(PRIMITIVE_CACHE_CAPACITY))


def canonical_rows(count: int) -> int:
    """``count`` rounded up to a multiple of 8 below 256 rows, of 1/16 of its octave above."""
    step = max(8, 1 << max(0, count.bit_length() - 5))
    return -(-count // step) * step


def _count(x: Tensor) -> int:
    return x.numel() // x.shape[-1]


def _rows_to_compute(x: Tensor, weight: Tensor, bias: Tensor | None, kind: str) -> int | None:
    """None to run the product on ``x`` as it is, else the (canonical) row count to pad it to."""
    count = _count(x)
    rows = canonical_rows(count)
    if rows == count:
        return None
    key = (count, weight.shape, bias is not None, kind)
    uses = _SEEN_SHAPES.get(key, 0)
    if uses >= _OFTEN:
        return None
    if len(_SEEN_SHAPES) >= _SEEN_LIMIT:
        _SEEN_SHAPES.clear()
    _SEEN_SHAPES[key] = uses + 1
    return rows


def _padded(x: Tensor, rows: int) -> Tensor:
    """``x``'s rows (``x`` flattened to 2-d) followed by zero rows, ``rows`` in all."""
    flat = x.reshape(-1, x.shape[-1])
    out = flat.new_empty(rows, flat.shape[1])
    out[: flat.shape[0]] = flat
    out[flat.shape[0] :] = 0.0
    return out


def linear(x: Tensor, weight: Tensor, bias: Tensor | None = None, activation: str = "none") -> Tensor:
    """``activation(F.linear(x, weight, bias))``, with ``activation`` "none", "relu" or "gelu" (erf, as
    ``nn.GELU()``). On the CPU in float32: oneDNN's product, with the activation fused when no gradient
    is asked (``uses_onednn``), else with autograd (``_OneDnnLinear``); torch's own everywhere else."""
    if _onednn_operands(x, weight, bias):
        # a slice of a larger matrix (a weight's column block) gets oneDNN's reference kernel, 20-100x
        # slower: such a weight is copied (a small matrix; with autograd)
        weight = weight.contiguous()
        if not _needs_grad(x, weight, bias):
            algorithm = "none" if activation == "gelu" else ""
            rows = _rows_to_compute(x, weight, bias, activation)
            if rows is None:
                return torch.ops.mkldnn._linear_pointwise(x, weight, bias, activation, [], algorithm)
            out = torch.ops.mkldnn._linear_pointwise(_padded(x, rows), weight, bias, activation, [], algorithm)
            return out[: _count(x)].view(*x.shape[:-1], weight.shape[0])
        # on rows: oneDNN's output of a 3-d input is a view, which autograd forbids changing in place
        rows = _OneDnnLinear.apply(x.reshape(-1, x.shape[-1]), weight, bias)
        return _ACTIVATIONS[activation](rows.view(*x.shape[:-1], weight.shape[0]))
    return _ACTIVATIONS[activation](F.linear(x, weight, bias))


def linear_add(x: Tensor, weight: Tensor, bias: Tensor | None, other: Tensor) -> Tensor:
    """``F.linear(x, weight, bias) + other`` (as ``add_``: a float32 ``other`` keeps the sum float32 under
    autocast); the sum fused into oneDNN's product where ``uses_onednn``, else after ``linear``."""
    if uses_onednn(x, weight, bias) and not _needs_grad(other) and other.dtype == torch.float32 \
            and other.shape[-1] == weight.shape[0] and other.shape[:-1] == x.shape[:-1]:
        weight = weight.contiguous()
        rows = _rows_to_compute(x, weight, bias, "add")
        if rows is None:
            return torch.ops.mkldnn._linear_pointwise.binary(x, other, weight, bias, "add")
        out = torch.ops.mkldnn._linear_pointwise(_padded(x, rows), weight, bias, "none", [], "")
        return out[: _count(x)].view(*x.shape[:-1], weight.shape[0]).add_(other)
    return add_(linear(x, weight, bias), other)


def activation_name(module: nn.Module) -> str | None:
    """The ``linear`` activation ``module`` computes ("relu", "gelu"), or None if it is another one."""
    if isinstance(module, nn.ReLU):
        return "relu"
    if isinstance(module, nn.GELU) and module.approximate == "none":
        return "gelu"
    return None


def linear_act(fc: nn.Linear, act: nn.Module, x: Tensor) -> Tensor:
    """``act(fc(x))`` for a Linear module and its activation, fused where ``linear`` can."""
    name = activation_name(act)
    if name is None:
        return act(linear(x, fc.weight, fc.bias))
    return linear(x, fc.weight, fc.bias, name)


def sequential(module: nn.Module, x: Tensor, add: Tensor | None = None) -> Tensor:
    """``module(x)`` (plus ``add``) for an ``nn.Linear``, ``nn.Sequential`` or ``Mlp`` (fc1, act, fc2), its
    Linear layers through ``linear``, each with the activation after it fused and ``add`` summed into the
    last (``linear_add``) where they can be; any other layer, or any other ``module``, runs as itself."""
    if isinstance(module, nn.Linear):
        layers: list[nn.Module] = [module]
    elif isinstance(module, Mlp):
        layers = [module.fc1, module.act, module.fc2]
    elif isinstance(module, nn.Sequential):
        layers = list(module)
    else:
        layers = [module]
    i = 0
    while i < len(layers):
        layer = layers[i]
        if isinstance(layer, nn.Linear):
            name = activation_name(layers[i + 1]) if i + 1 < len(layers) else None
            if add is not None and i == len(layers) - 1:
                return linear_add(x, layer.weight, layer.bias, add)
            x = linear(x, layer.weight, layer.bias, name or "none")
            i += 2 if name else 1
        else:
            x = layer(x)
            i += 1
    return x if add is None else x + add


def add_(fresh: Tensor, other: Tensor) -> Tensor:
    """``fresh + other``, into ``fresh`` (a temporary) when it can hold the sum's dtype. Under autocast a
    matrix product gives bfloat16 while the residual stream stays float32, as in the reference, where
    ``x + f(x)`` promotes to float32: then the sum is a new float32 tensor, not rounded into ``fresh``."""
    if torch.result_type(fresh, other) == fresh.dtype:
        return fresh.add_(other)
    return fresh + other


def matmul_dtype(x: Tensor) -> torch.dtype:
    """The dtype a matrix product of ``x`` gives: autocast's where it is on for ``x``'s device, else ``x``'s."""
    if torch.is_autocast_enabled(x.device.type):
        return torch.get_autocast_dtype(x.device.type)
    return x.dtype


SMALL_SOFTMAX = 16  # below this many entries per row, torch's softmax kernel is slow on the CPU


def softmax_(x: Tensor) -> Tensor:
    """Softmax over the last dim, in place when that is faster (no autograd)."""
    if x.shape[-1] >= SMALL_SOFTMAX or x.device.type != "cpu":
        return x.softmax(dim=-1)
    x -= x.amax(dim=-1, keepdim=True)
    x.exp_()
    return x.div_(x.sum(dim=-1, keepdim=True))


def batchnorm_affine(bn: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """Eval-mode BatchNorm as y = x * scale + shift (float64); it must have running statistics."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("an eval-mode BatchNorm without running statistics has no affine form")
    mean = bn.running_mean.double()
    inv_std = torch.rsqrt(bn.running_var.double() + bn.eps)
    weight = bn.weight.double() if bn.weight is not None else torch.ones_like(mean)
    bias = bn.bias.double() if bn.bias is not None else torch.zeros_like(mean)
    scale = weight * inv_std
    return scale, bias - mean * scale
