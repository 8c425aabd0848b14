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


def load_paper(paper: Path, deps: Path | None) -> tuple[dict[str, type], Callable, str]:
    """The paper's model classes, its ``collate_fn``, and notes on the dependencies found."""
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
    classes = {"forecast": model_forecast.ModelForecast, "pretrain": model_mae.ModelMAE}
    return classes, collate_fn, "; ".join(notes)
