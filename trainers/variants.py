"""The paper's variants and ablations as named settings of a model config, defined once.

``fmae train`` takes each as a flag (``--history-mask-ratio 0.4``) and ``fmae experiment sweep``
as a ``--vary NAME=V1,V2,...``; both go through ``apply_variant`` so a value means the same in
both. A setting belongs to the phases it changes: pre-training settings (masking, ratios, decoder
depth, loss weights) shape the masked autoencoder, whose encoder (depth included) fine-tuning then
inherits from the checkpoint; ``num-modes`` shapes the forecasting head; ``depth`` is the encoder's
Transformer blocks of the model trained first (pre-training, or the scratch model).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fmae_eval.models.config import ForecastConfig, PretrainConfig
from fmae_eval.models.constants import NUM_MODES
from fmae_eval.models.masking_strategies import MASKING_STRATEGIES

LOSS_TERM_ORDER = ("future", "history", "lane")  # PretrainConfig.loss_weights, the paper code's order


def parse_loss_weights(text: str) -> tuple[float, float, float]:
    """'1,1,0.35' (future, history, lane, the paper code's order) or 'history=1,future=0.5,lane=0' -> the
    (future, history, lane) weights; a named form must name all three."""
    parts = [p.strip() for p in text.replace(";", ",").split(",") if p.strip()]
    try:
        if any("=" in p for p in parts):
            named = {k.strip().lower(): float(v) for k, v in (p.split("=", 1) for p in parts)}
            if sorted(named) != sorted(LOSS_TERM_ORDER):
                raise ValueError
            return tuple(named[t] for t in LOSS_TERM_ORDER)  # type: ignore[return-value]
        if len(parts) != 3:
            raise ValueError
        return tuple(float(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise ValueError(f"loss weights {text!r}: give three numbers (future,history,lane), e.g. 1,1,0.35, or "
                         "name them, e.g. history=1,future=1,lane=0.35") from None


def format_loss_weights(weights: tuple[float, float, float]) -> str:
    """`weights` as "future=..,history=..,lane=.." (the form parse_loss_weights reads)."""
    return ",".join(f"{t}={w:g}" for t, w in zip(LOSS_TERM_ORDER, weights))


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise ValueError(f"{text} is not a positive integer")
    return value


def _num_modes(text: str) -> int:
    value = int(text)
    if not 1 <= value <= NUM_MODES:
        raise ValueError(f"the modes must be between 1 and {NUM_MODES} (the AV2 metrics and challenge score at most "
                         f"{NUM_MODES})")
    return value


def _masking(text: str) -> str:
    if text not in MASKING_STRATEGIES:
        raise ValueError(f"unknown masking strategy {text!r}; choose one of {', '.join(MASKING_STRATEGIES)}")
    return text


@dataclass(frozen=True)
class VariantSetting:
    """A setting `--vary` can change: how to parse its value and apply it to the pre-training / forecasting model."""
    name: str  # the flag without its dashes, as --vary takes it
    parse: Callable[[str], Any]
    pretrain: Callable[[PretrainConfig, Any], PretrainConfig] | None  # how it changes the pre-training model
    forecast: Callable[[ForecastConfig, Any], ForecastConfig] | None  # ... the scratch / fine-tuned model
    finetune: bool  # whether it applies to fine-tuning (False: the fine-tuned model inherits it, or not at all)
    help: str


def _encoder_depth(config, depth: int):
    return dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, depth=depth))


SETTINGS: dict[str, VariantSetting] = {
    s.name: s
    for s in (
        VariantSetting("history-mask-ratio", float, lambda c, v: dataclasses.replace(c, history_mask_ratio=v), None,
                       False, "alpha: the share of agents whose history is hidden (pre-training)"),
        VariantSetting("lane-mask-ratio", float, lambda c, v: dataclasses.replace(c, lane_mask_ratio=v), None,
                       False, "beta: the share of lane segments hidden (pre-training)"),
        VariantSetting("masking", _masking, lambda c, v: dataclasses.replace(c, masking=v), None, False,
                       "the masking strategy (pre-training)"),
        VariantSetting("decoder-depth", _positive_int, lambda c, v: dataclasses.replace(c, decoder_depth=v), None,
                       False, "Transformer blocks of the MAE decoder (pre-training)"),
        VariantSetting("loss-weights", parse_loss_weights, lambda c, v: dataclasses.replace(c, loss_weights=v),
                       None, False, "weights of the future, history and lane reconstruction terms (pre-training)"),
        VariantSetting("depth", _positive_int, _encoder_depth, _encoder_depth, False,
                       "Transformer blocks of the encoder (pre-training or scratch; fine-tuning inherits it)"),
        VariantSetting("num-modes", _num_modes, None, lambda c, v: dataclasses.replace(c, num_modes=v), True,
                       "forecast modes of the focal agent, 1 to 6 (fine-tuning or scratch)"),
    )
}


def setting(name: str) -> VariantSetting:
    """The VariantSetting named `name` (leading dashes, underscores and case ignored); raises ValueError if unknown."""
    key = name.strip().lower().lstrip("-").replace("_", "-")
    if key not in SETTINGS:
        raise ValueError(f"unknown variant setting {name!r}; choose one of {', '.join(SETTINGS)}")
    return SETTINGS[key]


def parse_value(name: str, text: str) -> Any:
    """`text` parsed as a value of setting `name`; raises ValueError naming the setting."""
    spec = setting(name)
    try:
        return spec.parse(text.strip())
    except ValueError as exc:
        raise ValueError(f"{spec.name}={text}: {exc}") from None


def apply_variant(config: ForecastConfig | PretrainConfig, values: dict[str, Any],
                  phase: str) -> ForecastConfig | PretrainConfig:
    """``config`` (of ``phase``: pretrain, finetune or scratch) with the settings of ``values`` that belong to
    that phase; a setting that belongs to no phase of the experiment is refused by ``check_phases``."""
    for name, value in values.items():
        spec = setting(name)
        forecast_phase = phase == "scratch" or (phase == "finetune" and spec.finetune)
        if phase == "pretrain" and spec.pretrain is not None:
            config = spec.pretrain(config, value)
        elif forecast_phase and spec.forecast is not None:
            config = spec.forecast(config, value)
    return config


def check_phases(names: list[str], phases: tuple[str, ...]) -> None:
    """Every setting must change a model of one of ``phases`` (e.g. no --masking for a scratch sweep)."""
    for name in names:
        spec = setting(name)
        used = (("pretrain" in phases and spec.pretrain is not None)
                or ("scratch" in phases and spec.forecast is not None)
                or ("finetune" in phases and spec.finetune))
        if not used:
            raise ValueError(f"{spec.name} does not change the models of {' + '.join(phases)}: it is "
                             f"{spec.help}")


def describe(values: dict[str, Any]) -> str:
    """'history-mask-ratio=0.4 depth=2': a variant's settings as --vary spells them."""
    parts = []
    for name, value in values.items():
        spec = setting(name)
        if spec.name == "loss-weights":
            text = format_loss_weights(tuple(value))
        elif isinstance(value, float):
            text = f"{value:g}"
        else:
            text = str(value)
        parts.append(f"{spec.name}={text}")
    return " ".join(parts) or "defaults"
