"""Forecast-MAE models: the forecasting and pre-training networks, batching, checkpoints.

Models take batches of tensors (``batch.collate``) and know nothing of DuckDB. Their modules
compute the reference; inference asks for the fast path explicitly with ``fast_forecaster``, training
with ``training_forward``.

Three rooms: ``nets/`` holds the paper's computation (the networks, module by module), ``fast/`` the
exact fast rewrites of it for inference and training (``nets`` never imports ``fast``), and this
folder what both share: ``batch``, ``config``, ``sizes``, ``checkpoint``, ``constants``,
``masking_strategies`` and ``kinds/`` (each model kind as data, a module per kind: ``MODEL_KINDS``).
"""

from fmae_eval.models.batch import SampleError, collate, validate_sample
from fmae_eval.models.checkpoint import (
    CheckpointError,
    CheckpointInfo,
    CheckpointMismatchError,
    EncoderTransfer,
    UnsafeCheckpointError,
    build_model,
    load_model,
    load_pretrained_encoder,
    read_checkpoint,
    save_checkpoint,
)
from fmae_eval.models.config import (
    AgentEmbeddingConfig,
    EncoderConfig,
    ForecastConfig,
    LaneEmbeddingConfig,
    MultiAgentConfig,
    PretrainConfig,
    config_from_dict,
    config_to_dict,
)
from fmae_eval.models.fast import (
    FastForecaster,
    FastTraining,
    fast_forecaster,
    training_forward,
)
from fmae_eval.models.nets.forecast import ForecastModel
from fmae_eval.models.nets.masking import SceneMask, sample_scene_mask
from fmae_eval.models.nets.multiagent import MultiAgentModel
from fmae_eval.models.nets.neighborhood_attention import (
    NeighborhoodAttention1D,
    neighborhood_attention_1d,
)
from fmae_eval.models.nets.pretrain import PretrainModel

__all__ = [
    "AgentEmbeddingConfig",
    "CheckpointError",
    "CheckpointInfo",
    "CheckpointMismatchError",
    "EncoderConfig",
    "EncoderTransfer",
    "FastForecaster",
    "FastTraining",
    "ForecastConfig",
    "ForecastModel",
    "LaneEmbeddingConfig",
    "MultiAgentConfig",
    "MultiAgentModel",
    "NeighborhoodAttention1D",
    "PretrainConfig",
    "PretrainModel",
    "SampleError",
    "SceneMask",
    "UnsafeCheckpointError",
    "build_model",
    "collate",
    "config_from_dict",
    "config_to_dict",
    "fast_forecaster",
    "load_model",
    "load_pretrained_encoder",
    "neighborhood_attention_1d",
    "read_checkpoint",
    "sample_scene_mask",
    "save_checkpoint",
    "training_forward",
    "validate_sample",
]
