"""The masked autoencoder's Phase: its three reconstruction losses, validated on the same masks every epoch."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from trainers.phases.base import Batches, Phase, loss_sums

PRETRAIN_TERMS = ("future_loss", "history_loss", "lane_loss")
VAL_MASK_SEED = 20230607  # pre-training validation hides the same tokens every epoch


def _pretrain_step(model: nn.Module, batch: dict) -> dict[str, Tensor]:
    out = model(batch)
    return {"loss": out["loss"], **{t: out[t] for t in PRETRAIN_TERMS}}


def _validate_pretrain(model: nn.Module, batches: Batches, device: torch.device) -> tuple[Tensor, Tensor]:
    generator = torch.Generator(device=device).manual_seed(VAL_MASK_SEED)
    losses = torch.zeros(1 + len(PRETRAIN_TERMS), dtype=torch.float64)
    count = torch.zeros((), dtype=torch.float64)
    for batch in batches:
        out = model(batch, generator=generator)
        size = len(batch["scenario_id"])
        losses += loss_sums(out, PRETRAIN_TERMS, size)
        count += size
    return losses, count.view(1)


PHASE = Phase("pretrain", PRETRAIN_TERMS, "val_loss", _pretrain_step, _validate_pretrain)
