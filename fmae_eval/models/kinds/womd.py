"""The WOMD task's model kind: the multi-agent network on WOMD's steps, its tensors the multi-agent model's
and its step buffer (a state dict with both kinds' markers is the subclass's: ``checkpoint.detect_kind``)."""

from __future__ import annotations

from fmae_eval.models import sizes
from fmae_eval.models.config import WomdConfig
from fmae_eval.models.kinds.base import ModelKind
from fmae_eval.models.kinds.multiagent import joint_forecaster
from fmae_eval.models.nets.womd import WomdModel

KIND = ModelKind("womd", WomdConfig, WomdModel, markers=("womd_steps",), sized=sizes.womd_config,
                 for_encoder=sizes.womd_config_for_encoder, forecaster=joint_forecaster,
                 leaves_out_unfeaturisable=True)
