"""The model kinds, as data: what a checkpoint's ``model_kind`` is, each defined once, in its own module.

A kind is one frozen ``ModelKind`` (``base.py``): its config and network classes, the top-level tensor
names that tell it in a checkpoint without fmae's header (the paper's Lightning files), its named sizes,
the forecasting model that fits a pre-trained encoder, and how ``fmae predict`` forecasts with it (its
inference path, as the rows of its task). Each kind is the ``KIND`` of a module of this folder named as
the kind: ``pretrain.py`` (the masked autoencoder), and one per ``Task.model_kind`` of a task with a model
(``fmae_eval/tasks.py``), read from the task that names it, as the submission layouts are. The
checkpoints (``checkpoint.py``), the predictor (``fmae_eval/predict/model_runner.py``), the trainers and
the API read ``MODEL_KINDS`` and never compare kind names. What training does with a kind (its loss and
validation) is its Phase, ``trainers/phases/NAME.py``, the one part a lower layer cannot hold.

A new kind: its module here (``KIND``, and its config class, a ``ModelConfig``, when no existing one
fits), its network (``nets/NAME.py``) and its Phase; no existing file is edited.
"""

from __future__ import annotations

from fmae_eval.models import sizes
from fmae_eval.models.config import ModelConfig
from fmae_eval.models.kinds.base import Forecaster, ModelKind, SceneForecast
from fmae_eval.models.kinds.pretrain import KIND as PRETRAIN_KIND
from fmae_eval.tasks import TASKS, named_part

__all__ = ["Forecaster", "MODEL_KINDS", "ModelKind", "SceneForecast", "config_class", "forecasting_kinds",
           "kind_of_config", "model_kind"]


MODEL_KINDS: dict[str, ModelKind] = {
    k.name: k
    for k in (
        *(named_part(f"{__name__}.{name}", "KIND", ModelKind)
          for name in dict.fromkeys(t.model_kind for t in TASKS.values() if t.has_model)),
        PRETRAIN_KIND,
    )
}
"""Checkpoint model_kind -> its ModelKind: the tasks' kinds in the order of TASKS, then pre-training's (the
order messages list them in)."""


def model_kind(name: str) -> ModelKind:
    """The ModelKind named `name`; raises ValueError naming the kinds for any other name."""
    if name not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {name!r}; expected one of {tuple(MODEL_KINDS)}")
    return MODEL_KINDS[name]


def config_class(name: str) -> type[ModelConfig]:
    """The config class of model kind `name`; raises ValueError if unknown."""
    return model_kind(name).config_class


def kind_of_config(config: object) -> ModelKind:
    """The ModelKind whose config `config` is: the first whose config class it is an instance of and, where
    kinds share the class (the joint head's), the one whose task has its step layout; raises TypeError for
    anything else."""
    found = [kind for kind in MODEL_KINDS.values() if isinstance(config, kind.config_class)]
    if not found:
        raise TypeError(f"not a model config: {type(config).__name__}")
    if len(found) == 1:
        return found[0]
    assert isinstance(config, ModelConfig)  # found: it is an instance of a kind's config class
    fitting = [kind for kind in found if kind.steps_fit(config)]
    if not fitting:
        layouts = ", ".join(f"{k.name}'s {k.task.history_steps} + {k.task.future_steps}" for k in found
                            if k.task is not None)
        steps = "{} + {}".format(*sizes.config_steps(config))
        raise TypeError(f"a {type(config).__name__} of {steps} steps is no model kind's (steps: {layouts})")
    return fitting[0]


def forecasting_kinds() -> tuple[ModelKind, ...]:
    """The kinds that forecast a task (the models of fine-tuning and of training from scratch)."""
    return tuple(k for k in MODEL_KINDS.values() if k.task is not None)
