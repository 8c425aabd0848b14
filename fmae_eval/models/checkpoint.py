"""Reading and writing model checkpoints.

Three layouts are read, always with ``torch.load(..., weights_only=True)``:

- the project's own: ``{"format": "fmae", "format_version", "model_kind",
  "model_config", "feature_version", "train_run", "state_dict"}``; the model is
  rebuilt from the stored config;
- a PyTorch Lightning checkpoint of the paper's code: ``state_dict`` maps
  ``net.<name>`` to tensors; the kind (forecast, multiagent -- the paper code's
  multi-agent baseline -- or pretrain) is told from the names, and the model has
  the paper's default sizes;
- a bare state dict (names with or without ``net.``), read like the above.

Loading is strict: every tensor must match the model by name and shape, with
nothing missing or unexpected, or ``CheckpointMismatchError`` lists what differs.
A file that needs arbitrary unpickling is refused (``UnsafeCheckpointError``).
"""

from __future__ import annotations

import math
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from fmae_eval.constants import AV2_HISTORY_NUM_TIMESTEPS
from fmae_eval.errors import FmaeError
from fmae_eval.files import UnreadableFile, atomic_write, open_regular
from fmae_eval.models.config import (
    ModelConfig,
    config_from_dict,
    config_to_dict,
)
from fmae_eval.models.constants import NUM_MODES
from fmae_eval.models.kinds import MODEL_KINDS, config_class, forecasting_kinds, kind_of_config, model_kind

FORMAT = "fmae"
FORMAT_VERSION = 1
LIGHTNING_PREFIX = "net."  # the paper's Lightning module keeps its model as ``self.net``
MESSAGE_NAME_LIMIT = 20  # names listed per category in an error message

MODEL_CLASSES: dict[str, type[nn.Module]] = {kind.name: kind.model_class for kind in MODEL_KINDS.values()}
"""Model kind -> its network (``ModelKind.model_class``), the classes ``build_model`` builds."""
# What a stored model_config may ask for: (lowest, highest) of each size, per element for tuples.
# Generous (the paper's model is far inside) yet bounded, so a crafted or damaged checkpoint cannot
# ask for a model that does not fit in memory. Step counts are not configurable: the models take
# them from fmae_eval.constants, and a checkpoint trained for others fails the shape comparison.
_MAX_WIDTH = 4096
CONFIG_BOUNDS: dict[str, tuple[float, float]] = {
    "encoder.embed_dim": (1, 1024),
    "encoder.depth": (1, 32),
    "encoder.num_heads": (1, 64),
    "encoder.mlp_ratio": (0.0, 16.0),
    "encoder.drop_path": (0.0, 1.0),
    "encoder.agent_embedding.dims": (1, 1024),
    "encoder.agent_embedding.depths": (1, 16),
    "encoder.agent_embedding.kernel_sizes": (1, AV2_HISTORY_NUM_TIMESTEPS),
    "encoder.agent_embedding.num_heads": (1, 64),
    "encoder.agent_embedding.mlp_ratio": (0.0, 16.0),
    "encoder.lane_embedding.hidden_dims": (1, _MAX_WIDTH),
    "num_modes": (1, NUM_MODES),  # the av2 challenge scores at most 6
    "head_hidden_dim": (1, _MAX_WIDTH),
    "decoder_depth": (1, 32),
    "history_mask_ratio": (0.0, 1.0),
    "lane_mask_ratio": (0.0, 1.0),
    "loss_weights": (0.0, 1000.0),
}
MAX_PYRAMID_LEVELS = 6  # each level halves the 50 history steps
MAX_MODEL_PARAMETERS = 100_000_000  # the paper's models have 1.9 M (forecast) and 3.1 M (pretrain)

# Top-level names of the encoder shared by both kinds (what fine-tuning takes from pre-training).
ENCODER_MODULES = ("actor_type_embed", "lane_type_embed", "hist_embed", "lane_embed", "pos_embed", "blocks", "norm")


class CheckpointError(FmaeError):
    """A checkpoint cannot be used; the message names the file and what to do."""


class UnsafeCheckpointError(CheckpointError):
    """The file needs arbitrary unpickling (which can run code), so it is not loaded."""


class CheckpointMismatchError(CheckpointError):
    """Tensor names or shapes differ from the model's; the lists are in the attributes."""

    def __init__(
        self,
        source: str,
        target: str,
        missing: list[tuple[str, tuple[int, ...]]],
        unexpected: list[tuple[str, tuple[int, ...]]],
        mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]],
        note: str = "",
    ) -> None:
        self.missing = tuple(missing)
        self.unexpected = tuple(unexpected)
        self.mismatched = tuple(mismatched)
        parts = []
        for label, items in (("missing", self.missing), ("unexpected", self.unexpected)):
            if items:
                parts.append(f"{len(items)} {label}: " + _listing(f"{name} {list(shape)}" for name, shape in items))
        if self.mismatched:
            parts.append(
                f"{len(self.mismatched)} with another shape: "
                + _listing(f"{n} checkpoint {list(a)} vs model {list(b)}" for n, a, b in self.mismatched)
            )
        if note:
            parts.insert(0, note)
        detail = "; ".join(parts)
        super().__init__(f"{source}: tensors do not match {target}: {detail}")


def _listing(items: Any) -> str:
    items = list(items)
    shown = ", ".join(items[:MESSAGE_NAME_LIMIT])
    return shown + (f", ... ({len(items) - MESSAGE_NAME_LIMIT} more)" if len(items) > MESSAGE_NAME_LIMIT else "")


@dataclass(frozen=True)
class CheckpointInfo:
    """Where a model came from. ``source_format`` is "fmae", "lightning" or "state_dict"."""

    path: Path | None
    source_format: str
    model_kind: str
    model_config: ModelConfig
    feature_version: str | None
    train_run: Any


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A checkpoint's info and its state dict, in the normalised layout (no model built)."""
    info: CheckpointInfo
    state_dict: dict[str, Tensor]


def build_model(kind: str, config: ModelConfig | None = None) -> nn.Module:
    """A freshly initialised model of ``kind`` (a key of ``MODEL_KINDS``: "forecast", "pretrain", ...)."""
    cls = config_class(kind)
    config = config or model_kind(kind).default_config()
    if not isinstance(config, cls):
        raise TypeError(f"a {kind} model needs a {cls.__name__}, got {type(config).__name__}")
    return MODEL_CLASSES[kind](config)


def _torch_load(path: Path) -> Any:
    try:
        with open_regular(path) as stream:  # a FIFO or a device would hang torch.load or fill memory
            return torch.load(stream, map_location="cpu", weights_only=True)
    except UnreadableFile as err:
        raise CheckpointError(f"{err}") from None
    except pickle.UnpicklingError as err:
        found = re.search(r"Unsupported (global: GLOBAL \S+|operand \d+)", str(err))
        why = f" ({found.group(0)})" if found else ""
        raise UnsafeCheckpointError(
            f"{path}: refused: loading it needs arbitrary Python unpickling{why}, which can run code; "
            "export its state dict to a plain tensor file in a trusted environment and load that"
        ) from None
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint file") from None
    except Exception as err:  # torch reports corrupt or foreign files with many exception types
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from err


def _tensor_dict(values: Any, source: str) -> dict[str, Tensor]:
    if not isinstance(values, Mapping) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in values.items()
    ):
        raise CheckpointError(f"{source}: the state dict must map parameter names to tensors")
    return dict(values)


def detect_kind(names: Any, source: str) -> str:
    """The model kind of a state dict, told from its top-level module names (``ModelKind.markers``)."""
    tops = {name.split(".", 1)[0] for name in names}
    found = [kind.name for kind in MODEL_KINDS.values() if tops & set(kind.markers)]
    # a kind whose network extends another found kind's (the WOMD model, the multi-agent one) has both
    # kinds' markers: it is the extended one
    found = [name for name in found if not any(
        other != name and issubclass(MODEL_KINDS[other].model_class, MODEL_KINDS[name].model_class) for other in found)]
    if len(found) != 1:
        raise CheckpointError(
            f"{source}: cannot tell whether this is a forecasting, multi-agent or pre-training checkpoint "
            f"(top-level names: {', '.join(sorted(tops)[:MESSAGE_NAME_LIMIT])})"
        )
    return found[0]


def interpret_checkpoint(obj: Any, source: str, path: Path | None = None) -> LoadedCheckpoint:
    """Tell the layout of a loaded checkpoint object and normalise it."""
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{source}: expected a dict checkpoint, found {type(obj).__name__}")
    if obj.get("format") == FORMAT:
        return _own_format(obj, source, path)
    if "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        raw, layout = _tensor_dict(obj["state_dict"], source), "lightning"
        state = {k[len(LIGHTNING_PREFIX) :] if k.startswith(LIGHTNING_PREFIX) else k: v for k, v in raw.items()}
    else:
        state, layout = _tensor_dict(obj, source), "state_dict"
        if state and all(k.startswith(LIGHTNING_PREFIX) for k in state):
            state = {k[len(LIGHTNING_PREFIX) :]: v for k, v in state.items()}
    kind = detect_kind(state, source)
    info = CheckpointInfo(path, layout, kind, model_kind(kind).default_config(), None, None)
    return LoadedCheckpoint(info, state)


def _own_format(obj: Mapping[str, Any], source: str, path: Path | None) -> LoadedCheckpoint:
    version = obj.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{source}: checkpoint format version {version!r} is not supported (this fmae reads up to "
            f"{FORMAT_VERSION}); upgrade fmae"
        )
    kind = obj.get("model_kind")
    if not isinstance(kind, str) or kind not in MODEL_KINDS:  # a crafted file's list is not a dict key
        raise CheckpointError(f"{source}: model_kind {kind!r} is not one of {', '.join(MODEL_KINDS)}")
    if not isinstance(obj.get("model_config"), Mapping):
        raise CheckpointError(f"{source}: model_config is missing, so the model cannot be rebuilt")
    try:
        config = config_from_dict(config_class(kind), obj["model_config"])
        told = kind_of_config(config).name  # a config class two kinds share is the kind's of its steps
    except (TypeError, ValueError, AttributeError) as err:
        raise CheckpointError(f"{source}: stored model_config is invalid: {err}") from None
    if told != kind:
        raise CheckpointError(f"{source}: stored model_config is a {told} model's, not a {kind} one's; the checkpoint "
                              "is damaged or was not written by fmae")
    check_config_bounds(config, source)
    state = _tensor_dict(obj.get("state_dict"), source)
    info = CheckpointInfo(path, FORMAT, kind, config, obj.get("feature_version"), obj.get("train_run"))
    return LoadedCheckpoint(info, state)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_config_bounds(config: ModelConfig, source: str) -> None:
    """CheckpointError naming the field unless every size of ``config`` lies within CONFIG_BOUNDS."""
    for path, (lowest, highest) in CONFIG_BOUNDS.items():
        node: Any = config
        for part in path.split("."):
            node = getattr(node, part, None)
        if node is None:
            continue  # a field of the other kind's config
        values = node if isinstance(node, tuple) else (node,)
        integral = _is_int(lowest)
        if isinstance(node, tuple) and path.startswith("encoder.agent_embedding.") and len(node) > MAX_PYRAMID_LEVELS:
            raise CheckpointError(f"{source}: model_config {path} has {len(node)} levels, at most "
                                  f"{MAX_PYRAMID_LEVELS}; the checkpoint is damaged or was not written by fmae")
        for value in values:
            kind_ok = _is_int(value) if integral else (isinstance(value, (int, float)) and not isinstance(value, bool))
            if not kind_ok or not (lowest <= value <= highest) or (not integral and not math.isfinite(value)):
                what = "an integer" if integral else "a number"
                raise CheckpointError(
                    f"{source}: model_config {path} = {node!r} is not {what} in {lowest}..{highest}; "
                    "the checkpoint is damaged or was not written by fmae"
                )


class _SkipInitOnMeta(TorchFunctionMode):
    """``torch.nn.init`` functions leave meta tensors alone: they have no values to initialise.

    (Run on meta, ``normal_`` falls back to a Python decomposition that imports torch._dynamo,
    about a second and a half; the shapes do not depend on it.)
    """

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if getattr(func, "__module__", None) == "torch.nn.init":
            target = args[0] if args else kwargs.get("tensor")
            if isinstance(target, Tensor) and target.is_meta:
                return target
        return func(*args, **kwargs)


def expected_shapes(kind: str, config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the state dict of a ``kind`` model built from ``config``, without allocating it."""
    with torch.device("meta"), _SkipInitOnMeta():
        model = build_model(kind, config)
    return {name: tuple(t.shape) for name, t in model.state_dict().items()}


def check_checkpoint_shapes(loaded: LoadedCheckpoint, source: str) -> None:
    """Before any model is built: the model the checkpoint's config describes is of a sane size,
    and the checkpoint's tensors match its names and shapes (``CheckpointMismatchError`` otherwise)."""
    info = loaded.info
    expected = expected_shapes(info.model_kind, info.model_config)
    parameters = sum(math.prod(shape) for shape in expected.values())
    if parameters > MAX_MODEL_PARAMETERS:
        raise CheckpointError(
            f"{source}: model_config describes a model of {parameters:,} parameters, more than the "
            f"{MAX_MODEL_PARAMETERS:,} accepted; the checkpoint is damaged or was not written by fmae"
        )
    compare_shapes(expected, loaded.state_dict, source, MODEL_CLASSES[info.model_kind].__name__)


def check_finite(state_dict: Mapping[str, Tensor], source: str) -> None:
    """CheckpointError naming the first tensor holding a NaN or an infinity (after the shape check:
    the shapes are then the model's, so this allocates nothing unexpected)."""
    for name, tensor in state_dict.items():
        if tensor.is_floating_point() or tensor.is_complex():
            bad = int((~torch.isfinite(tensor)).sum())
            if bad:
                raise CheckpointError(
                    f"{source}: tensor {name} holds {bad} non-finite value(s) (NaN or infinite); the file is damaged "
                    "or its training diverged: use an earlier checkpoint"
                )


def read_checkpoint(path: str | os.PathLike[str]) -> LoadedCheckpoint:
    """Load a checkpoint file (weights only) and normalise its layout; no model is built."""
    path = Path(path)
    return interpret_checkpoint(_torch_load(path), str(path), path)


def compare_shapes(
    expected: Mapping[str, tuple[int, ...]], state_dict: Mapping[str, Tensor], source: str, target: str
) -> None:
    """Raise ``CheckpointMismatchError`` unless names and shapes are exactly ``expected``."""
    found = {name: tuple(t.shape) for name, t in state_dict.items()}
    missing = [(n, s) for n, s in expected.items() if n not in found]
    unexpected = [(n, s) for n, s in found.items() if n not in expected]
    mismatched = [(n, found[n], s) for n, s in expected.items() if n in found and found[n] != s]
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(source, target, missing, unexpected, mismatched)


def compare_state_dict(model: nn.Module, state_dict: Mapping[str, Tensor], source: str) -> None:
    """Raise ``CheckpointMismatchError`` unless names and shapes match the model exactly."""
    expected = {name: tuple(t.shape) for name, t in model.state_dict().items()}
    compare_shapes(expected, state_dict, source, type(model).__name__)


def load_state_dict_strict(model: nn.Module, state_dict: Mapping[str, Tensor], source: str) -> None:
    """Loads `state_dict` into `model`; raises CheckpointMismatchError unless names and shapes match exactly."""
    compare_state_dict(model, state_dict, source)
    result = model.load_state_dict(state_dict, strict=True)
    if result.missing_keys or result.unexpected_keys:  # cannot happen after the comparison
        raise CheckpointError(f"{source}: load_state_dict reported {result}")


def load_model(path: str | os.PathLike[str]) -> tuple[nn.Module, CheckpointInfo]:
    """Rebuild the model a checkpoint describes and load it strictly; returned in eval mode.

    The config's sizes and the tensors' shapes are checked before the model is built, and
    every tensor must be finite.
    """
    loaded = read_checkpoint(path)
    check_checkpoint_shapes(loaded, str(path))
    check_finite(loaded.state_dict, str(path))
    model = build_model(loaded.info.model_kind, loaded.info.model_config)
    load_state_dict_strict(model, loaded.state_dict, str(path))
    return model.eval(), loaded.info


def _check_plain(value: Any, where: str) -> None:
    """Only values a weights-only load can read back (no custom classes)."""
    if value is None or isinstance(value, (str, int, float, bool)):
        return
    if isinstance(value, (list, tuple)):
        for item in value:
            _check_plain(item, where)
        return
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        for item in value.values():
            _check_plain(item, where)
        return
    raise TypeError(f"{where} must hold only str, int, float, bool, None, lists and dicts; found {type(value).__name__}")


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    kind: str,
    config: ModelConfig,
    feature_version: str | None,
    train_run: Any = None,
) -> Path:
    """Write the project's checkpoint atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    cls = config_class(kind)
    if not isinstance(model, MODEL_CLASSES[kind]) or not isinstance(config, cls) or kind_of_config(config).name != kind:
        raise TypeError(f"a {kind} checkpoint needs a {MODEL_CLASSES[kind].__name__} and a {cls.__name__} of its kind")
    if getattr(model, "config", None) != config:
        raise ValueError("config differs from the one the model was built with; pass model.config")
    _check_plain(feature_version, "feature_version")
    _check_plain(train_run, "train_run")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_kind": kind,
        "model_config": config_to_dict(config),
        "feature_version": feature_version,
        "train_run": train_run,
        "state_dict": {name: t.detach().cpu() for name, t in model.state_dict().items()},
    }
    save_torch_file(payload, path, verify=True)
    return path


def _os_error_behind(exc: BaseException) -> OSError | None:
    """The OSError that torch's writer met (a full disk), which torch.save reports as a RuntimeError
    (`unexpected pos ...`) with the OSError as its context."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, OSError):
            return cause
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return None


def save_torch_file(obj: Any, path: Path, *, verify: bool = False) -> None:
    """torch.save of `obj` to `path` atomically and durably (fmae_eval.files.atomic_write: a temp
    file beside it, fsynced, renamed; created with the umask's permissions like any other file);
    `verify`: read back before it is published. A write that fails (a full disk) raises the OSError
    behind torch's RuntimeError, so that callers report it as the file they could not write; the
    file at `path`, if any, stays as it was."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as handle:  # through Python's file: the OSError of a failed write is kept
            try:
                torch.save(obj, handle)
                handle.flush()
            except RuntimeError as exc:
                found = _os_error_behind(exc)
                if found is None:
                    raise
                raise OSError(found.errno, found.strerror, str(path)) from exc
        if verify:
            torch.load(tmp, map_location="cpu", weights_only=True)  # never publish an unreadable file

    atomic_write(Path(path), write, durable=True)


def is_encoder_tensor(name: str) -> bool:
    """Whether tensor `name` belongs to the encoder (ENCODER_MODULES), the part pre-training passes on."""
    return name.split(".", 1)[0] in ENCODER_MODULES


@dataclass(frozen=True)
class EncoderTransfer:
    """What ``load_pretrained_encoder`` did; each a sorted tuple of names."""

    loaded: tuple[str, ...]  # forecast-model tensors taken from the checkpoint
    left_at_init: tuple[str, ...]  # forecast-model tensors keeping their initial values
    ignored: tuple[str, ...]  # checkpoint tensors not used (decoder, future branch, mask tokens ...)


def load_pretrained_encoder(
    model: nn.Module,
    source: str | os.PathLike[str] | Mapping[str, Tensor] | LoadedCheckpoint,
    allow_partial: bool = False,
) -> EncoderTransfer:
    """Copy the shared encoder tensors of a pre-training checkpoint into a forecasting model.

    ``source`` is a pretrain checkpoint file (any layout), one already read (``read_checkpoint``:
    the file is not read again) or a state dict. Every encoder tensor must be present with the
    model's shape unless ``allow_partial``; with none matched it always raises. The heads stay at init.
    ``model`` is the network of a kind that forecasts (``kinds.forecasting_kinds``).
    """
    classes = tuple(kind.model_class for kind in forecasting_kinds())
    if not isinstance(model, classes):
        raise TypeError(f"expected a {' or a '.join(c.__name__ for c in classes)}, got {type(model).__name__}")
    if isinstance(source, Mapping):
        name = "<state dict>"
        state = _tensor_dict(source, name)
        if state and all(k.startswith(LIGHTNING_PREFIX) for k in state):
            state = {k[len(LIGHTNING_PREFIX) :]: v for k, v in state.items()}
    else:
        if isinstance(source, LoadedCheckpoint):
            loaded = source
            name = str(loaded.info.path) if loaded.info.path is not None else "<checkpoint>"
        else:
            name = str(source)
            loaded = read_checkpoint(source)
        if not MODEL_KINDS[loaded.info.model_kind].pretraining:
            raise CheckpointError(f"{name}: is a {loaded.info.model_kind} checkpoint; fine-tuning starts from a pretrain one")
        state = loaded.state_dict
    target = model.state_dict()
    encoder = [n for n in target if is_encoder_tensor(n)]
    taken = {n: state[n] for n in encoder if n in state and tuple(state[n].shape) == tuple(target[n].shape)}
    missing = [(n, tuple(target[n].shape)) for n in encoder if n not in state]
    mismatched = [(n, tuple(state[n].shape), tuple(target[n].shape)) for n in encoder if n in state and n not in taken]
    if mismatched or not taken or (missing and not allow_partial):
        note = "no encoder tensor matched" if not taken else ""
        raise CheckpointMismatchError(name, "the forecasting model's encoder", missing, [], mismatched, note)
    check_finite(taken, name)
    left = tuple(sorted(n for n in target if n not in taken))
    result = model.load_state_dict(taken, strict=False)
    if sorted(result.missing_keys) != list(left) or result.unexpected_keys:
        raise CheckpointError(f"{name}: partial load reported {result}, expected missing {left}")
    return EncoderTransfer(tuple(sorted(taken)), left, tuple(sorted(set(state) - set(taken))))
