"""The WOMD task's model kind: the multi-agent network and config on the WOMD task's steps, its tensors the
multi-agent model's and its step buffer (a state dict with both kinds' markers is the subclass's:
``checkpoint.detect_kind``; a config, ``MultiAgentConfig``, is the kind's whose task has its steps)."""

from __future__ import annotations

from fmae_eval.models import sizes
from fmae_eval.models.config import EncoderConfig, MultiAgentConfig
from fmae_eval.models.kinds.base import ModelKind
from fmae_eval.models.kinds.multiagent import joint_forecaster
from fmae_eval.models.nets.womd import WomdModel
from fmae_eval.tasks import TASKS, WOMD

_TASK = TASKS[WOMD]


def _sized(size: str, drop_path: float) -> MultiAgentConfig:
    """The multi-agent model of a named size, on the WOMD task's steps."""
    return sizes.with_steps(sizes.multiagent_config(size, drop_path), _TASK.history_steps, _TASK.future_steps)


def _for_encoder(encoder: EncoderConfig, drop_path: float) -> MultiAgentConfig:
    """The multi-agent model around a given (pre-trained) encoder, on the WOMD task's steps."""
    return sizes.with_steps(sizes.multiagent_config_for_encoder(encoder, drop_path), _TASK.history_steps,
                            _TASK.future_steps)


KIND = ModelKind("womd", MultiAgentConfig, WomdModel, markers=("womd_steps",), sized=_sized,
                 for_encoder=_for_encoder, forecaster=joint_forecaster, leaves_out_unfeaturisable=True)
