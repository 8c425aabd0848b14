"""Typed views of the networks' submodule containers, for the fast paths.

torch types an item of an ``nn.ModuleList`` or ``nn.Sequential`` as ``nn.Module``, whatever the
container holds. The networks (``fmae_eval.models.nets``) fill each container with one kind of
module; the functions here name that kind for the type checker. Each is a ``typing.cast`` of the
container itself: nothing is copied or checked, so a loop over a view is the loop over the
container (the fast paths check what their rewrites rely on themselves: ``supports_fast_path``,
``train_fast.applies``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

from torch import nn

from fmae_eval.models.nets.agent_embedding import AgentEmbedding, NALayer, NALevel
from fmae_eval.models.nets.layers import TransformerBlock


def transformer_blocks(blocks: nn.ModuleList) -> Sequence[TransformerBlock]:
    """An encoder's or decoder's blocks (``encoder_blocks``: TransformerBlocks); slices stay views."""
    return cast("Sequence[TransformerBlock]", blocks)


def pyramid_levels(module: AgentEmbedding) -> Sequence[NALevel]:
    """The levels of an agent embedding's pyramid, finest first."""
    return cast("Sequence[NALevel]", module.levels)


def level_blocks(level: NALevel) -> Sequence[NALayer]:
    """The neighbourhood-attention blocks of one pyramid level."""
    return cast("Sequence[NALayer]", level.blocks)


def lateral_convs(module: AgentEmbedding) -> Sequence[nn.Conv1d]:
    """The lateral convolutions of an agent embedding's pyramid, one per level."""
    return cast("Sequence[nn.Conv1d]", module.lateral_convs)


def linear_layer(stack: nn.Sequential, index: int) -> nn.Linear:
    """Layer ``index`` of an MLP built as a ``Sequential`` whose layer there is an ``nn.Linear``."""
    return cast(nn.Linear, stack[index])


def pointnet_stage(stage: nn.Sequential) -> tuple[nn.Conv1d, nn.BatchNorm1d, nn.Module, nn.Conv1d]:
    """The layers of one stage of ``LaneEmbedding`` (``first_conv``, ``second_conv``): Conv1d, BatchNorm1d,
    ReLU, Conv1d."""
    return cast("tuple[nn.Conv1d, nn.BatchNorm1d, nn.Module, nn.Conv1d]", tuple(stage))
