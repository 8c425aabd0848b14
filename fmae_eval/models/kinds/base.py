"""What a model kind is: ``ModelKind`` (a checkpoint's ``model_kind`` and everything it stands for) and
``SceneForecast``, the rows of its task that its forecaster gives. Each kind is one module of this folder
that makes its ``KIND``; ``fmae_eval.models.kinds`` reads them into ``MODEL_KINDS``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor, nn

from fmae_eval.models import sizes
from fmae_eval.models.config import EncoderConfig, ModelConfig
from fmae_eval.models.nets import scene
from fmae_eval.tasks import MODEL_KIND_TASKS, Task


@dataclass(frozen=True)
class SceneForecast:
    """One batch's forecasts as the rows of its task, in each scene's local frame.

    y_hat: (B, K, A, T, 2) float64 positions of A forecast slots per scene over the task's T future steps
    (relative to the scene's origin, not to each agent); pi: (B, K) logits of the K modes (joint worlds:
    one per scene); agents: (B, A) int64 index of each slot's agent in the batch's agents (its
    ``track_ids``), -1 where a slot holds no forecast. Each slot with an agent is one forecast track of the run.
    """

    y_hat: Tensor
    pi: Tensor
    agents: Tensor


Forecaster = Callable[[scene.Batch], SceneForecast]
"""An eval-mode model's forecast of a collated batch (called under ``torch.inference_mode``)."""


@dataclass(frozen=True)
class ModelKind:
    """One model kind: a checkpoint's ``model_kind`` and everything that name stands for.

    name: the checkpoint's ``model_kind`` (and ``Task.model_kind`` of the task it forecasts), the name of
      the module of ``fmae_eval/models/kinds/`` that makes it;
    config_class / model_class: its frozen config (a ``ModelConfig``) and the network built from it (the
      kinds tell a config or a network by ``isinstance``: a subclass of another kind's would be taken for
      it); two kinds may share a config class when their tasks' step layouts differ (the joint head's,
      ``MultiAgentConfig``: ``kinds.kind_of_config`` tells them by the config's steps);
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


    def default_config(self) -> ModelConfig:
        """Its config class's defaults (the paper's sizes) on its task's step layout: what a checkpoint of the
        kind without fmae's header is read as, and the model ``checkpoint.build_model`` builds unless told."""
        config = self.config_class()
        task = self.task
        return config if task is None else sizes.with_steps(config, task.history_steps, task.future_steps)

    def steps_fit(self, config: ModelConfig) -> bool:
        """Whether `config` is on its task's step layout (a kind without a task takes any)."""
        task = self.task
        return task is None or sizes.config_steps(config) == (task.history_steps, task.future_steps)
