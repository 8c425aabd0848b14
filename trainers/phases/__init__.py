"""What differs between pre-training and forecasting: the step's losses, validation and its line.

One Phase per model kind (``PHASES``): the training half of a kind, the part
``fmae_eval/models/kinds/`` (which the models' layer holds) cannot. Each is the ``PHASE`` of the module
of this folder named as its kind (``forecast.py``, ``pretrain.py``, ...), read for every kind of
``MODEL_KINDS``, so a new kind adds its module and edits nothing here. A phase knows nothing of
optimisers, checkpoints or processes; ``engine.py`` runs any phase the same way.
"""

from __future__ import annotations

from torch import Tensor, nn

from fmae_eval.models.config import ModelConfig
from fmae_eval.models.kinds import MODEL_KINDS, kind_of_config
from fmae_eval.tasks import named_part
from trainers.phases.base import Batches, Phase
from trainers.phases.forecast import PHASE as FORECAST
from trainers.phases.pretrain import PHASE as PRETRAIN
from trainers.phases.pretrain import PRETRAIN_TERMS, VAL_MASK_SEED

__all__ = ["Batches", "FORECAST", "PHASES", "PRETRAIN", "PRETRAIN_TERMS", "Phase", "VAL_MASK_SEED", "build_model",
           "finish_validation", "phase_for"]


PHASES: dict[str, Phase] = {kind: named_part(f"{__name__}.{kind}", "PHASE", Phase) for kind in MODEL_KINDS}
"""Model kind -> its Phase: one per kind of fmae_eval.models.kinds.MODEL_KINDS (tests/test_tasks.py checks)."""


def phase_for(kind: str) -> Phase:
    """The Phase of model kind `kind`; raises ValueError for a kind without one."""
    if kind not in PHASES:
        raise ValueError(f"no training phase for model kind {kind!r}; expected one of {', '.join(PHASES)}")
    return PHASES[kind]


def finish_validation(phase: Phase, sums: Tensor, counts: Tensor) -> dict[str, float]:
    """Summed (over ranks) validation values -> means, named as ``phase.metric_names()``."""
    num_losses = 1 + len(phase.terms)
    n = max(float(counts[0]), 1.0)
    values = [float(v) / n for v in sums[:num_losses]]
    if phase.finish is not None:
        values += phase.finish(sums[num_losses:], counts[1:])
    return dict(zip(phase.metric_names(), values))


def build_model(config: ModelConfig) -> nn.Module:
    """A new, randomly initialised model for `config` (the network of its kind)."""
    return kind_of_config(config).model_class(config)
