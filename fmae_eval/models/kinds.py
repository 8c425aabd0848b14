"""The model kinds, as data: what a checkpoint's ``model_kind`` is, defined once.

A kind is one frozen ``ModelKind`` in ``MODEL_KINDS``: its config and network classes, the
top-level tensor names that tell it in a checkpoint without fmae's header (the paper's Lightning
files), its named sizes, the forecasting model that fits a pre-trained encoder, and how ``fmae
predict`` forecasts with it (its inference path, as the rows of its task). The checkpoints
(``checkpoint.py``), the predictor (``fmae_eval/predict/model_runner.py``), the trainers and the
API read these fields and never compare kind names. The task a kind forecasts is the ``Task``
whose ``model_kind`` it is (``fmae_eval/tasks.py``); what training does with it (its loss and
validation) is its ``trainers/phases.py`` Phase, the one part a lower layer cannot hold.

A new kind: its config class (``config.py``), its network (``nets/``), one entry here and its Phase.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from fmae_eval.models import sizes
from fmae_eval.models.config import (
    EncoderConfig,
    ForecastConfig,
    ModelConfig,
    MultiAgentConfig,
    PretrainConfig,
    WomdConfig,
)
from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.fast.fast_forecast import fast_forecaster
from fmae_eval.models.fast.fast_multiagent import fast_multiagent
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.forecast import ForecastModel
from fmae_eval.models.nets.multiagent import MultiAgentModel, scored_agents
from fmae_eval.models.nets.pretrain import PretrainModel
from fmae_eval.models.nets.womd import WomdModel
from fmae_eval.tasks import MODEL_KIND_TASKS, Task


@dataclass(frozen=True)
class SceneForecast:
    """One batch's forecasts as the rows of its task, in each scene's local frame.

    y_hat: (B, K, A, 60, 2) float64 positions of A forecast slots per scene (relative to the scene's
    origin, not to each agent); pi: (B, K) logits of the K modes (joint worlds: one per scene);
    agents: (B, A) int64 index of each slot's agent in the batch's agents (its ``track_ids``), -1
    where a slot holds no forecast. Each slot with an agent is one forecast track of the run.
    """

    y_hat: Tensor
    pi: Tensor
    agents: Tensor


Forecaster = Callable[[scene.Batch], SceneForecast]
"""An eval-mode model's forecast of a collated batch (called under ``torch.inference_mode``)."""


@dataclass(frozen=True)
class ModelKind:
    """One model kind: a checkpoint's ``model_kind`` and everything that name stands for.

    name: the checkpoint's ``model_kind`` (and ``Task.model_kind`` of the task it forecasts);
    config_class / model_class: its frozen config and the network built from it;
    markers: top-level tensor names only its state dicts have (a checkpoint without fmae's header,
      the paper's Lightning file or a bare state dict, is told by them);
    sized: its config of a named size (``sizes.SIZES``) and drop-path rate;
    for_encoder: a forecasting kind's config around a pre-trained encoder (fine-tuning), None for others;
    forecaster: a forecasting kind's inference (``fmae predict``): the eval-mode model -> its
      ``Forecaster`` (the fast path where there is one), None for a kind that forecasts nothing;
    leaves_out_unfeaturisable: ``fmae predict`` leaves out (and records in ingest_errors) a scenario
      that cannot be featurised for its task; False: such a scenario fails the run;
    pretraining: the masked autoencoder whose encoder fine-tuning starts from (``--init``).
    """

    name: str
    config_class: type[ModelConfig]
    model_class: type[nn.Module]
    markers: tuple[str, ...]
    sized: Callable[[str, float], ModelConfig]
    for_encoder: Callable[[EncoderConfig, float], ModelConfig] | None = None
    forecaster: Callable[[nn.Module], Forecaster] | None = None
    leaves_out_unfeaturisable: bool = False
    pretraining: bool = False

    @property
    def task(self) -> Task | None:
        """The task its models forecast (None: pre-training forecasts none)."""
        return MODEL_KIND_TASKS.get(self.name)


def _focal_forecaster(model: nn.Module) -> Forecaster:
    """The focal track's modes, one slot per scene (``fast_forecaster``)."""
    if not isinstance(model, ForecastModel):
        raise TypeError(f"a forecast model is a ForecastModel, got {type(model).__name__}")
    fast = fast_forecaster(model)

    def forecast(batch: scene.Batch) -> SceneForecast:
        out = fast.forecast_focal(batch)  # y_hat (B, K, 60, 2), in the frame centred on the focal track
        y_hat = out["y_hat"].double().unsqueeze(2)
        agents = torch.full((y_hat.shape[0], 1), FOCAL_AGENT, dtype=torch.long, device=y_hat.device)
        return SceneForecast(y_hat, out["pi"], agents)

    return forecast


def _joint_forecaster(model: nn.Module) -> Forecaster:
    """Every scored agent's trajectory in each joint world (``fast_multiagent``), one slot per agent."""
    if not isinstance(model, MultiAgentModel):
        raise TypeError(f"a multiagent model is a MultiAgentModel, got {type(model).__name__}")
    fast = fast_multiagent(model)

    def forecast(batch: scene.Batch) -> SceneForecast:
        scored = scored_agents(batch)
        out = fast.forecast(batch, scored)  # the scored agents' trajectories only, each from its own position
        centres = scene.tensor(batch, "x_centers").double()  # each agent's current position, local frame
        y_hat = out["y_hat"].double() + centres[:, None, :, None, :]  # (B, K, N, 60, 2)
        slots = torch.arange(scored.shape[1], device=scored.device).expand_as(scored)
        return SceneForecast(y_hat, out["pi"], torch.where(scored, slots, -1))

    return forecast


MODEL_KINDS: dict[str, ModelKind] = {
    k.name: k
    for k in (
        ModelKind("forecast", ForecastConfig, ForecastModel, markers=("decoder", "dense_predictor"),
                  sized=sizes.forecast_config, for_encoder=sizes.forecast_config_for_encoder,
                  forecaster=_focal_forecaster),
        ModelKind("pretrain", PretrainConfig, PretrainModel,
                  markers=("future_embed", "decoder_blocks", "decoder_embed", "history_mask_token", "lane_pred"),
                  sized=sizes.pretrain_config, pretraining=True),
        ModelKind("multiagent", MultiAgentConfig, MultiAgentModel,  # the paper code's multi-agent baseline
                  markers=("traj_decoder", "prob_decoder", "one_hot_mask"),
                  sized=sizes.multiagent_config, for_encoder=sizes.multiagent_config_for_encoder,
                  forecaster=_joint_forecaster, leaves_out_unfeaturisable=True),
        # the WOMD task's: the multi-agent network on WOMD's steps, its tensors the multi-agent model's and
        # its step buffer (a state dict with both kinds' markers is the subclass's: checkpoint.detect_kind)
        ModelKind("womd", WomdConfig, WomdModel, markers=("womd_steps",), sized=sizes.womd_config,
                  for_encoder=sizes.womd_config_for_encoder, forecaster=_joint_forecaster,
                  leaves_out_unfeaturisable=True),
    )
}
"""Checkpoint model_kind -> its ModelKind; the order is the one messages list them in."""


def model_kind(name: str) -> ModelKind:
    """The ModelKind named `name`; raises ValueError naming the kinds for any other name."""
    if name not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {name!r}; expected one of {tuple(MODEL_KINDS)}")
    return MODEL_KINDS[name]


def config_class(name: str) -> type[ModelConfig]:
    """The config class of model kind `name`; raises ValueError if unknown."""
    return model_kind(name).config_class


def kind_of_config(config: object) -> ModelKind:
    """The ModelKind whose config `config` is; raises TypeError for anything else."""
    for kind in MODEL_KINDS.values():
        if isinstance(config, kind.config_class):
            return kind
    raise TypeError(f"not a model config: {type(config).__name__}")


def forecasting_kinds() -> tuple[ModelKind, ...]:
    """The kinds that forecast a task (the models of fine-tuning and of training from scratch)."""
    return tuple(k for k in MODEL_KINDS.values() if k.task is not None)
