"""The WOMD task's network: the multi-agent model (``multiagent.py``) on WOMD's step layout.

Its encoder and its joint head are the multi-agent model's, module for module and under the same
tensor names; what differs is the head's output length (``WomdConfig.future_steps``, 80 steps of
WOMD's 8 s future; the history embedding takes any number of history steps, 11 here). Why the joint
head rather than the single-agent head applied to each track to predict: docs/womd-task.md, "The model".

A class of its own, so that the model kinds (fmae_eval/models/kinds/) tell its checkpoints and
configs from the multi-agent ones (``WomdConfig`` is no ``MultiAgentConfig``); its state dict holds one
tensor more, the buffer ``womd_steps`` ((history, future) steps), which tells a WOMD state dict without
fmae's header from a multi-agent one (``ModelKind.markers``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from fmae_eval.models.config import WomdConfig
from fmae_eval.models.nets.multiagent import MultiAgentModel


class WomdModel(MultiAgentModel):
    """forward(batch) -> {"y_hat": (B, K, N, future_steps, 2), "pi": (B, K) logits}: K joint worlds of the
    N agents, each agent's trajectory relative to its own current position (as ``MultiAgentModel``)."""

    womd_steps: Tensor  # (2,) int64 buffer: the config's (history_steps, future_steps)

    def __init__(self, config: WomdConfig | None = None) -> None:
        config = config or WomdConfig()
        super().__init__(config)
        self.register_buffer("womd_steps", torch.tensor([config.history_steps, config.future_steps]))
