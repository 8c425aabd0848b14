"""The WOMD task's network: the multi-agent model (``multiagent.py``) on WOMD's step layout.

Its encoder and its joint head are the multi-agent model's, module for module and under the same
tensor names, and so is its config (a ``MultiAgentConfig`` on the WOMD task's steps); what differs is the
head's output length (``MultiAgentConfig.future_steps``, 80 steps of WOMD's 8 s future; the history
embedding takes any number of history steps, 11 here). Why the joint
head rather than the single-agent head applied to each track to predict: docs/womd-task.md, "The model".

A class of its own, so that the model kinds (fmae_eval/models/kinds/) tell its checkpoints and
configs from the multi-agent ones (a config by its steps, the WOMD task's); its state dict holds one
tensor more, the buffer ``womd_steps`` ((history, future) steps), which tells a WOMD state dict without
fmae's header from a multi-agent one (``ModelKind.markers``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from fmae_eval.constants import WOMD_FUTURE_NUM_TIMESTEPS, WOMD_HISTORY_NUM_TIMESTEPS
from fmae_eval.models.config import MultiAgentConfig
from fmae_eval.models.nets.multiagent import MultiAgentModel


class WomdModel(MultiAgentModel):
    """forward(batch) -> {"y_hat": (B, K, N, future_steps, 2), "pi": (B, K) logits}: K joint worlds of the
    N agents, each agent's trajectory relative to its own current position (as ``MultiAgentModel``)."""

    womd_steps: Tensor  # (2,) int64 buffer: the config's (history_steps, future_steps)

    def __init__(self, config: MultiAgentConfig | None = None) -> None:
        config = config or MultiAgentConfig(history_steps=WOMD_HISTORY_NUM_TIMESTEPS, future_steps=WOMD_FUTURE_NUM_TIMESTEPS)
        super().__init__(config)
        self.register_buffer("womd_steps", torch.tensor([config.history_steps, config.future_steps]))
