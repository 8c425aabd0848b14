"""Frozen model configurations; defaults are the paper's sizes.

A configuration round-trips through plain dicts (``config_to_dict`` /
``config_from_dict``) so a checkpoint can store it and rebuild the same model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, AV2_HISTORY_NUM_TIMESTEPS
from fmae_eval.models.constants import NUM_MODES
from fmae_eval.models.masking_strategies import MASKING_STRATEGIES, unknown_strategy_message


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class AgentEmbeddingConfig:
    """The neighbourhood-attention feature pyramid over one agent's time series.

    Level i works at width ``dims[i]`` with ``depths[i]`` blocks; a stride-2
    convolution maps level i to level i + 1, so each dim must double the last.
    """

    dims: tuple[int, ...] = (32, 64, 128)
    depths: tuple[int, ...] = (2, 2, 2)
    kernel_sizes: tuple[int, ...] = (3, 3, 5)
    num_heads: tuple[int, ...] = (2, 4, 8)
    mlp_ratio: float = 3.0

    def __post_init__(self) -> None:
        n = len(self.dims)
        _check(n >= 1, "agent embedding needs at least one level")
        _check(
            len(self.depths) == len(self.kernel_sizes) == len(self.num_heads) == n,
            f"dims, depths, kernel_sizes and num_heads must have the same length, got {self}",
        )
        for lower, upper in zip(self.dims, self.dims[1:]):
            _check(upper == 2 * lower, f"each level's dim must double the previous one: {self.dims}")
        for dim, heads in zip(self.dims, self.num_heads):
            _check(dim % heads == 0, f"dim {dim} is not divisible by {heads} heads")
        for k in self.kernel_sizes:
            _check(k >= 1 and k % 2 == 1, f"kernel sizes must be odd and positive: {self.kernel_sizes}")
        _check(all(d >= 1 for d in self.depths), f"depths must be positive: {self.depths}")


@dataclass(frozen=True)
class LaneEmbeddingConfig:
    """The mini-PointNet over lane points: widths of its two stages."""

    hidden_dims: tuple[int, int] = (128, 256)

    def __post_init__(self) -> None:
        _check(len(self.hidden_dims) == 2, f"lane embedding needs two hidden dims: {self.hidden_dims}")


@dataclass(frozen=True)
class EncoderConfig:
    """Token embeddings plus the pre-norm Transformer encoder shared by both models."""

    embed_dim: int = 128
    depth: int = 4
    num_heads: int = 8
    mlp_ratio: float = 4.0
    drop_path: float = 0.2  # rises linearly from 0 over the blocks (and the pyramid)
    agent_embedding: AgentEmbeddingConfig = field(default_factory=AgentEmbeddingConfig)
    lane_embedding: LaneEmbeddingConfig = field(default_factory=LaneEmbeddingConfig)
    # Training only: the lane embedding's BatchNorm takes its batch statistics from the real lanes
    # alone. False is the paper's code, whose statistics include every zero-filled padded lane slot
    # of the batch (README "Where the paper's code departs from its text"). Eval mode is unaffected.
    bn_real_lanes_only: bool = False

    def __post_init__(self) -> None:
        _check(isinstance(self.bn_real_lanes_only, bool), "bn_real_lanes_only must be true or false")
        _check(self.embed_dim % self.num_heads == 0, "embed_dim must be divisible by num_heads")
        _check(self.depth >= 1, "encoder depth must be positive")
        _check(0.0 <= self.drop_path < 1.0, "drop_path must be in [0, 1)")


@dataclass(frozen=True)
class ModelConfig:
    """What every model kind's config is: a frozen dataclass around the encoder (its first field), the
    rest its own. A kind's config subclasses it (in ``config.py`` or in the kind's own module,
    ``fmae_eval/models/kinds/NAME.py``); which kind a config is of, ``kinds.kind_of_config`` says."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)


@dataclass(frozen=True)
class ForecastConfig(ModelConfig):
    """The fine-tuned forecasting model: encoder, multimodal and dense heads."""

    num_modes: int = NUM_MODES  # 1..6 to train (trainers.config): the AV2 metrics score at most 6 modes
    head_hidden_dim: int = 256

    @property
    def history_steps(self) -> int:
        """Argoverse 2's history steps (the single-agent task's)."""
        return AV2_HISTORY_NUM_TIMESTEPS

    @property
    def future_steps(self) -> int:
        """Argoverse 2's future steps: the length of the forecasting heads' trajectories."""
        return AV2_FUTURE_NUM_TIMESTEPS


@dataclass(frozen=True)
class PretrainConfig(ModelConfig):
    """The masked-autoencoder pre-training model.

    ``history_mask_ratio`` is the share of agents with a valid future whose
    history is hidden (they show their future instead; rounded down).
    ``lane_mask_ratio`` is the share of real lane segments hidden (rounded down).
    ``loss_weights`` weight the (future L1, history L1, lane MSE) losses (the paper code's order).
    ``masking`` is the strategy of the paper's masking ablation (``masking_strategies.MASKING_STRATEGIES``,
    one per row of its table; "complementary" is the paper's method, row 6); a strategy masking the
    futures at random hides a share ``history_mask_ratio`` of them; a term the strategy never hides is not trained
    (``effective_loss_weights``).
    ``mae_exclude_padding``: the encoder ignores the padded slots of its packed visible tokens.
    False is the paper's code: each token group (histories, futures, lanes) is packed and
    zero-padded on its own, and the padded slots are attended with +1 added to their scores
    (a float key-padding mask of 1.0), not excluded (README "Where the paper's code departs
    from its text").
    """

    decoder_depth: int = 4
    history_mask_ratio: float = 0.5
    lane_mask_ratio: float = 0.5
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 0.35)
    mae_exclude_padding: bool = False
    masking: str = "complementary"
    # the step layout it reconstructs (its task's Task.history_steps / future_steps): the two heads'
    # output lengths; Argoverse 2's by default (and for every checkpoint saved before the field existed)
    history_steps: int = AV2_HISTORY_NUM_TIMESTEPS
    future_steps: int = AV2_FUTURE_NUM_TIMESTEPS

    def __post_init__(self) -> None:
        _check_steps(self.history_steps, self.future_steps)
        _check(self.masking in MASKING_STRATEGIES, unknown_strategy_message(self.masking))
        _check(all(w >= 0.0 for w in self.loss_weights), f"loss weights must not be negative: {self.loss_weights}")
        _check(isinstance(self.mae_exclude_padding, bool), "mae_exclude_padding must be true or false")
        _check(0.0 <= self.history_mask_ratio <= 1.0, "history_mask_ratio must be in [0, 1]")
        _check(0.0 <= self.lane_mask_ratio <= 1.0, "lane_mask_ratio must be in [0, 1]")
        _check(len(self.loss_weights) == 3, "loss_weights are (future, history, lane)")
        _check(self.decoder_depth >= 1, "decoder depth must be positive")

    def effective_loss_weights(self) -> tuple[float, float, float]:
        """``loss_weights`` with 0 for each term (future, history, lane) the masking strategy does not train."""
        targets = MASKING_STRATEGIES[self.masking].targets()
        return tuple(w if t else 0.0 for w, t in zip(self.loss_weights, targets))  # type: ignore[return-value]


@dataclass(frozen=True)
class MultiAgentConfig(ModelConfig):
    """The joint-head forecasting model (fmae_eval/models/nets/multiagent.py, and the WOMD task's network,
    nets/womd.py): the same encoder, a joint head decoding ``num_modes`` joint modes for every agent;
    ``head_hidden_dim`` is the first width of its trajectory MLP (the paper code's 2 x embed_dim).
    ``history_steps`` / ``future_steps`` are its task's step layout (Task.history_steps, future_steps;
    set from the Task when a run is configured, ``sizes.with_steps``): the head decodes ``future_steps``
    positions per agent and mode; the encoder does not depend on them. Argoverse 2's by default (and for
    every multi-agent checkpoint saved before the fields existed); WOMD's for the WOMD kind, whose
    checkpoints stored them (as the fields of a ``WomdConfig``, this class's before the two were one)."""

    num_modes: int = NUM_MODES
    head_hidden_dim: int = 256
    history_steps: int = AV2_HISTORY_NUM_TIMESTEPS
    future_steps: int = AV2_FUTURE_NUM_TIMESTEPS

    def __post_init__(self) -> None:
        _check_steps(self.history_steps, self.future_steps)


def _check_steps(history: int, future: int) -> None:
    _check(isinstance(history, int) and isinstance(future, int) and history >= 2 and future >= 1,
           f"a model needs at least 2 history steps and 1 future step, got {history} and {future}")


def config_to_dict(config: Any) -> dict[str, Any]:
    """A plain nested dict of the config (tuples kept), safe for weights-only checkpoints."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a config dataclass instance, got {type(config).__name__}")
    return dataclasses.asdict(config)


def _nested(cls: type) -> dict[str, type]:
    """The fields of config class `cls` that hold a config themselves: those whose default is made by
    a dataclass (``field(default_factory=EncoderConfig)``), so a new config class needs no entry here."""
    nested: dict[str, type] = {}
    for f in dataclasses.fields(cls):
        factory = f.default_factory
        if isinstance(factory, type) and dataclasses.is_dataclass(factory):
            nested[f.name] = factory
    return nested


def config_from_dict(cls: type, values: Mapping[str, Any]) -> Any:
    """Rebuild ``cls`` from ``config_to_dict`` output; unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {', '.join(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, value in values.items():
        nested = _nested(cls).get(name)
        if nested is not None:
            kwargs[name] = config_from_dict(nested, value)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)
