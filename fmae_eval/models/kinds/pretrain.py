"""The pre-training model kind: the masked autoencoder, whose encoder fine-tuning starts from (it forecasts
no task, so no Task names it: ``fmae_eval.models.kinds`` reads it whatever the tasks)."""

from __future__ import annotations

from fmae_eval.models import sizes
from fmae_eval.models.config import PretrainConfig
from fmae_eval.models.kinds.base import ModelKind
from fmae_eval.models.nets.pretrain import PretrainModel

KIND = ModelKind("pretrain", PretrainConfig, PretrainModel,
                 markers=("future_embed", "decoder_blocks", "decoder_embed", "history_mask_token", "lane_pred"),
                 sized=sizes.pretrain_config, pretraining=True)
