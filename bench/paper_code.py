"""The paper's model code (jchengai/forecast-mae), imported from a copy given by path at run time.

Shared by ``bench/paper_bench.py`` and ``bench/paper_e2e_bench.py``; it imports nothing of fmae (the
end-to-end bench times the paper's side in a process of its own, without fmae's imports). ``load_paper``
puts the copy's root (the folder holding ``src/``) and the side folder of its two model dependencies
(timm, natten) on ``sys.path``; docs/performance.md "Against the paper's code" says how to install them.
"""

from __future__ import annotations

import importlib.util
import inspect
import sys
import types
from pathlib import Path
from typing import Any, Callable, Union

import torch
from torch import Tensor


class PaperUnavailable(Exception):
    """The paper's modules cannot be imported from the paths given; the message says why."""


# ---- the paper's code, imported from the path given ----

def _load_file_module(name: str, path: Path) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PaperUnavailable(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _timm_drop_path(deps: Path | None) -> str:
    """Make ``timm.models.layers.DropPath`` importable; returns a note on how.

    timm's package imports torchvision, whose only PyPI build needs a CUDA torch (its C extension does not
    load against the CPU torch). The paper uses nothing of timm but ``DropPath``, which lives in
    ``timm/layers/drop.py`` with no import beyond torch: when the package does not import, that file of
    the installed timm is loaded on its own and registered as ``timm.models.layers``."""
    try:
        from timm.models.layers import DropPath  # noqa: F401  # lazy: the paper's optional dependency
        return "timm imported"
    except Exception as exc:  # timm missing, or its import of torchvision failing
        reason = f"{type(exc).__name__}: {exc}"
    for name in [m for m in sys.modules if m == "timm" or m.startswith("timm.")]:
        del sys.modules[name]
    roots = [deps] if deps else []
    roots += [Path(p) for p in sys.path if p]
    drop = next((r / "timm" / "layers" / "drop.py" for r in roots if (r / "timm" / "layers" / "drop.py").is_file()), None)
    if drop is None:
        raise PaperUnavailable(f"timm does not import ({reason}) and no timm/layers/drop.py is installed")
    module = _load_file_module("timm.layers.drop", drop)
    package, models = types.ModuleType("timm"), types.ModuleType("timm.models")
    layers = types.ModuleType("timm.models.layers")
    layers.DropPath = module.DropPath  # type: ignore[attr-defined]
    package.models, models.layers = models, layers  # type: ignore[attr-defined]
    sys.modules.update({"timm": package, "timm.models": models, "timm.models.layers": layers})
    return f"timm's package does not import ({reason[:80]}); DropPath loaded from {drop}"


def _import_natten() -> types.ModuleType:
    """``import natten``, with the two things natten 0.17 needs from torch that a CPU build of torch 2.13
    lacks: the type alias ``torch.cuda._device_t`` (gone from torch; natten uses it in annotations) and,
    while natten is imported, a ``torch.cuda.get_device_capability`` that answers (0, 0) without CUDA
    (natten reads the CUDA device's capability at import, which raises on a torch built without CUDA).
    Nothing else is changed; natten's CPU kernels are its own."""
    if not hasattr(torch.cuda, "_device_t"):
        torch.cuda._device_t = Union[torch.device, str, int, None]  # type: ignore[attr-defined]
    capability = torch.cuda.get_device_capability
    if not torch.cuda.is_available():
        torch.cuda.get_device_capability = lambda device=None: (0, 0)
    try:
        import natten  # lazy: the paper's optional dependency, from --paper-deps
    finally:
        torch.cuda.get_device_capability = capability
    return natten


def neighbourhood_bias(rpb: Tensor | None, length: int, kernel: int, dtype: torch.dtype) -> Tensor:
    """The additive term of 1-D neighbourhood attention (dilation 1, not causal) as a dense (heads or 1,
    length, length) matrix: key j is in query i's window when start(i) <= j < start(i) + kernel, where
    start(i) = min(max(i - kernel // 2, 0), length - kernel) (a window at the sequence's ends is shifted
    inward, never cut); in the window the relative position bias ``rpb[h, j - i + kernel - 1]``
    (0 without one), outside it -inf."""
    i = torch.arange(length).unsqueeze(1)
    j = torch.arange(length).unsqueeze(0)
    start = (i - kernel // 2).clamp(min=0).clamp(max=max(length - kernel, 0))
    outside = (j < start) | (j >= start + kernel)
    if rpb is None:
        bias = torch.zeros(1, length, length, dtype=dtype)
    else:
        bias = rpb[:, (j - i + kernel - 1).clamp(0, 2 * kernel - 2)]
    return bias.masked_fill(outside.unsqueeze(0), float("-inf"))


def dense_attention_class(base: type) -> type:
    """A subclass of natten's ``NeighborhoodAttention1D`` (``base``: the class the paper's layers build,
    parameters and their names unchanged, so the same state dict loads) whose forward computes the same
    neighbourhood attention densely with torch's own operations: every query against every key of its
    (short) sequence, the keys outside its window masked out. For ``--paper-attention dense``: the paper's
    model without natten's CPU kernels, whose cost on these short sequences dominates its forward."""

    class DenseNeighborhoodAttention1D(base):
        def forward(self, x: Tensor) -> Tensor:
            batch, length, channels = x.shape
            kernel = self.kernel_size[0] if isinstance(self.kernel_size, (tuple, list)) else self.kernel_size
            qkv = self.qkv(x).reshape(batch, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0] * self.scale, qkv[1], qkv[2]
            logits = q @ k.transpose(-2, -1) + neighbourhood_bias(self.rpb, length, kernel, x.dtype)
            attention = self.attn_drop(logits.softmax(dim=-1))
            out = (attention @ v).permute(0, 2, 1, 3).reshape(batch, length, channels)
            return self.proj_drop(self.proj(out))

    return DenseNeighborhoodAttention1D


def check_dense_attention(natten_class: type, dense_class: type) -> tuple[str, bool]:
    """natten's module against the dense one, same weights, on the sequence lengths and kernels of the
    paper's agent embedding (50, 25, 13 steps; kernels 3, 3, 5) and edge cases: outputs and input
    gradients, float64."""
    worst = 0.0
    torch.manual_seed(0)
    for length, kernel in ((50, 3), (25, 3), (13, 5), (5, 5), (7, 3)):
        ref = natten_class(dim=32, num_heads=4, kernel_size=kernel).double()
        dense = dense_class(dim=32, num_heads=4, kernel_size=kernel).double()
        if ref.rpb is not None:
            torch.nn.init.normal_(ref.rpb, std=0.5)
        dense.load_state_dict(ref.state_dict())
        x = torch.randn(3, length, 32, dtype=torch.float64, requires_grad=True)
        out_ref = ref(x)
        (grad_ref,) = torch.autograd.grad(out_ref.square().sum(), x)
        out_dense = dense(x)
        (grad_dense,) = torch.autograd.grad(out_dense.square().sum(), x)
        worst = max(worst, (out_ref - out_dense).abs().max().item(), (grad_ref - grad_dense).abs().max().item())
    ok = worst < 1e-10
    return (f"dense neighbourhood attention against natten's (float64, outputs and input gradients, "
            f"lengths 50/25/13/5/7): {worst:.1e} (tolerance 1e-10): {'OK' if ok else 'DIFFERENT'}"), ok


def load_paper(paper: Path, deps: Path | None, attention: str = "natten") -> tuple[dict[str, type], Callable, str]:
    """The paper's model classes, its ``collate_fn``, and notes on the dependencies found. ``attention``:
    ``natten`` (the paper's agent embedding on natten's kernels) or ``dense`` (the same module computed
    by `dense_attention_class`, checked against natten's first)."""
    if not (paper / "src" / "model" / "model_forecast.py").is_file():
        raise PaperUnavailable(f"{paper} has no src/model/model_forecast.py (give the folder holding the paper's src/)")
    if deps is not None:
        sys.path.insert(0, str(deps))
    sys.path.insert(0, str(paper))
    notes = [_timm_drop_path(deps)]
    try:
        natten = _import_natten()
        from src.datamodule.av2_dataset import collate_fn  # lazy: the paper's code, from --paper
        from src.model import model_forecast, model_mae  # lazy: the paper's code, from --paper
        from src.model.layers import agent_embedding  # lazy: the paper's code, from --paper
    except Exception as exc:
        raise PaperUnavailable(f"the paper's modules do not import from {paper}: {type(exc).__name__}: {exc}") from exc
    # natten 0.14, which the paper was written against, always gave NeighborhoodAttention1D a relative
    # position bias; from 0.15 on it is opt-in (rel_pos_bias, default False). The paper's checkpoints and
    # its computation have it, so the paper's layers get it here.
    signature = inspect.signature(natten.NeighborhoodAttention1D.__init__)
    if "rel_pos_bias" in signature.parameters:
        class WithPositionBias(natten.NeighborhoodAttention1D):
            def __init__(self, *args: Any, **kwargs: Any) -> None:
                super().__init__(*args, rel_pos_bias=True, **kwargs)

        agent_embedding.NeighborhoodAttention1D = WithPositionBias
        notes.append(f"natten {natten.__version__} (rel_pos_bias=True, as natten 0.14's module)")
    else:
        notes.append(f"natten {natten.__version__}")
    if attention == "dense":
        natten_class = agent_embedding.NeighborhoodAttention1D
        dense_class = dense_attention_class(natten_class)
        line, ok = check_dense_attention(natten_class, dense_class)
        if not ok:
            raise PaperUnavailable(line)
        agent_embedding.NeighborhoodAttention1D = dense_class
        notes.append("natten's NeighborhoodAttention1D computed densely in torch (--paper-attention dense; " + line + ")")
    classes = {"forecast": model_forecast.ModelForecast, "pretrain": model_mae.ModelMAE}
    return classes, collate_fn, "; ".join(notes)
