"""Named model sizes: the paper's, and smaller ones for CPU experiments and tests."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

from fmae_eval.models.config import (
    AgentEmbeddingConfig,
    EncoderConfig,
    ForecastConfig,
    LaneEmbeddingConfig,
    MultiAgentConfig,
    PretrainConfig,
)
from fmae_eval.models.constants import NUM_MODES

PAPER_DROP_PATH = 0.2
HeadConfigT = TypeVar("HeadConfigT")

_ENCODERS: dict[str, EncoderConfig] = {
    "paper": EncoderConfig(),
    "small": EncoderConfig(
        embed_dim=64,
        depth=2,
        num_heads=4,
        mlp_ratio=4.0,
        agent_embedding=AgentEmbeddingConfig(
            dims=(16, 32, 64), depths=(1, 1, 1), kernel_sizes=(3, 3, 5), num_heads=(1, 2, 4), mlp_ratio=3.0
        ),
        lane_embedding=LaneEmbeddingConfig(hidden_dims=(32, 64)),
    ),
    "tiny": EncoderConfig(
        embed_dim=16,
        depth=1,
        num_heads=2,
        mlp_ratio=2.0,
        agent_embedding=AgentEmbeddingConfig(
            dims=(4, 8), depths=(1, 1), kernel_sizes=(3, 3), num_heads=(1, 2), mlp_ratio=2.0
        ),
        lane_embedding=LaneEmbeddingConfig(hidden_dims=(8, 16)),
    ),
}
_HEAD_HIDDEN = {"paper": 256, "small": 128, "tiny": 16}
_DECODER_DEPTH = {"paper": 4, "small": 2, "tiny": 1}

SIZES = tuple(_ENCODERS)


def _known(size: str) -> None:
    if size not in _ENCODERS:
        raise ValueError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")


def encoder_config(size: str, drop_path: float = PAPER_DROP_PATH) -> EncoderConfig:
    """The encoder of model size `size` with drop-path rate `drop_path`; raises ValueError for an unknown size."""
    _known(size)
    return dataclasses.replace(_ENCODERS[size], drop_path=drop_path)


def head_config(cls: Callable[..., HeadConfigT], size: str, drop_path: float = PAPER_DROP_PATH) -> HeadConfigT:
    """The config `cls` (a forecasting head on the encoder: fields ``encoder`` and ``head_hidden_dim``)
    of model size `size`, its head as wide as the size's forecasting heads."""
    return cls(encoder=encoder_config(size, drop_path), head_hidden_dim=_HEAD_HIDDEN[size])


def head_config_for_encoder(cls: Callable[..., HeadConfigT], encoder: EncoderConfig, drop_path: float,
                            **fields: Any) -> HeadConfigT:
    """The config `cls` (as ``head_config``) around a given (pre-trained) encoder, its depth included;
    its head sized like the encoder's named size (the paper's when it is none); `fields`: its other values."""
    head_size = size_of(encoder) or "paper"
    return cls(encoder=dataclasses.replace(encoder, drop_path=drop_path), head_hidden_dim=_HEAD_HIDDEN[head_size],
               **fields)


def forecast_config(size: str, drop_path: float = PAPER_DROP_PATH) -> ForecastConfig:
    """The forecasting model config of model size `size`."""
    return head_config(ForecastConfig, size, drop_path)


def pretrain_config(size: str, drop_path: float = PAPER_DROP_PATH) -> PretrainConfig:
    """The pre-training model config of model size `size`."""
    return PretrainConfig(encoder=encoder_config(size, drop_path), decoder_depth=_DECODER_DEPTH[size])


def size_of(encoder: EncoderConfig) -> str | None:
    """The named size whose encoder this is (depth, drop path and training options aside), or None."""
    for size, known in _ENCODERS.items():
        if dataclasses.replace(known, depth=encoder.depth, drop_path=encoder.drop_path,
                               bn_real_lanes_only=encoder.bn_real_lanes_only) == encoder:
            return size
    return None


def forecast_config_for_encoder(encoder: EncoderConfig, drop_path: float, num_modes: int = NUM_MODES) -> ForecastConfig:
    """A forecasting model around a given (pre-trained) encoder, its depth included; heads sized like the
    encoder's named size."""
    return head_config_for_encoder(ForecastConfig, encoder, drop_path, num_modes=num_modes)


def multiagent_config(size: str, drop_path: float = PAPER_DROP_PATH) -> MultiAgentConfig:
    """The multi-agent model of a named size (its joint head as wide as the forecasting heads)."""
    return head_config(MultiAgentConfig, size, drop_path)


def multiagent_config_for_encoder(encoder: EncoderConfig, drop_path: float) -> MultiAgentConfig:
    """A multi-agent model around a given (pre-trained) encoder; head sized like the encoder's named size."""
    return head_config_for_encoder(MultiAgentConfig, encoder, drop_path)


def config_steps(config: Any) -> tuple[int, int]:
    """(history, future): the step layout a model config is for (its ``history_steps``, ``future_steps``)."""
    return int(config.history_steps), int(config.future_steps)


def with_steps(config: HeadConfigT, history: int, future: int) -> HeadConfigT:
    """``config`` for a task of `history` + `future` steps (``Task.history_steps``, ``future_steps``): its
    step fields set where it has them; a config of a fixed layout (the Argoverse 2 kinds') must already
    have it. Raises ValueError naming both layouts otherwise."""
    fields = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    if {"history_steps", "future_steps"} <= fields:
        return dataclasses.replace(config, history_steps=history, future_steps=future)  # type: ignore[type-var]
    if config_steps(config) != (history, future):
        raise ValueError(f"a {type(config).__name__} forecasts {config_steps(config)[0]} + "
                         f"{config_steps(config)[1]} steps, not {history} + {future}")
    return config


def with_depth(config: ForecastConfig | PretrainConfig, depth: int | None = None,
               decoder_depth: int | None = None) -> ForecastConfig | PretrainConfig:
    """``config`` with another encoder depth (Transformer blocks) and, pre-training, decoder depth;
    None keeps the size's value."""
    if depth is not None:
        config = dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, depth=depth))
    if decoder_depth is not None:
        if not isinstance(config, PretrainConfig):
            raise ValueError("a decoder depth is a pre-training setting")
        config = dataclasses.replace(config, decoder_depth=decoder_depth)
    return config
