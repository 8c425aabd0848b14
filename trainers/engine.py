"""One training epoch and one validation pass, for any phase (see ``phases/``).

Losses and metrics are summed per scenario on each rank and added over ranks,
so the numbers are the same whatever the number of processes. The epoch also
measures how long each step waited for its batch (``data_wait_share``).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from fmae_eval.distributed import Dist
from fmae_eval.errors import FmaeError
from trainers.config import Recipe
from trainers.data import to_device
from trainers.optim import clip_gradients
from trainers.phases import Phase, finish_validation

SHOWN_SCENARIOS = 20  # scenario ids named in a non-finite-loss message


class NonFiniteLossError(FmaeError):
    """A training loss was NaN or infinite; the message names the batch's scenarios."""


@dataclass(frozen=True)
class EpochStats:
    """One epoch on all ranks: mean loss terms per scenario, scenarios, seconds, share of time waiting for data,
    optimiser steps."""
    losses: dict[str, float]  # "loss" and the phase's terms, means per scenario over all ranks
    scenarios: int  # over all ranks
    seconds: float
    data_wait_share: float  # time waiting for batches / step time, averaged over ranks
    steps: int = 0  # optimiser steps (each rank takes the same steps together)

    @property
    def scenarios_per_s(self) -> float:
        """Scenarios trained per second (0 if no time passed)."""
        return self.scenarios / self.seconds if self.seconds > 0 else 0.0


def autocast(device: torch.device, bf16: bool) -> contextlib.AbstractContextManager:
    """bfloat16 autocast on `device` if `bf16`, else a no-op context."""
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def _non_finite_inputs(batch: dict) -> list[str]:
    """Scenarios of the batch with a NaN or infinite input value."""
    bad = torch.zeros(len(batch["scenario_id"]), dtype=torch.bool)
    for value in batch.values():
        if isinstance(value, Tensor) and value.is_floating_point() and value.ndim >= 1:
            flat = value.reshape(value.shape[0], -1) if value.ndim > 1 else value.unsqueeze(-1)
            bad |= (~torch.isfinite(flat)).any(dim=-1).cpu()
    return [sid for sid, b in zip(batch["scenario_id"], bad.tolist()) if b]


def _listing(ids: list[str]) -> str:
    shown = ", ".join(ids[:SHOWN_SCENARIOS])
    return shown + (f" ... ({len(ids) - SHOWN_SCENARIOS} more)" if len(ids) > SHOWN_SCENARIOS else "")


def _check_finite(value: Tensor, what: str, batch: dict, dist: Dist, epoch: int, step: int) -> None:
    """Every rank learns whether any rank's ``value`` is non-finite, and all stop together."""
    finite = bool(torch.isfinite(value.detach()).all())
    flag = dist.all_reduce_max(torch.tensor([0.0 if finite else 1.0]))
    if float(flag[0]) == 0.0:
        return
    mine = None if finite else (_non_finite_inputs(batch), list(batch["scenario_id"]))
    reports = [r for r in dist.all_gather_object(mine) if r is not None]
    culprits = [sid for inputs, _ in reports for sid in inputs]
    if culprits:
        detail = f"non-finite input values in scenario(s) {_listing(culprits)}"
    else:
        detail = f"in the batch of scenario(s) {_listing([sid for _, batch_ids in reports for sid in batch_ids])}"
    raise NonFiniteLossError(
        f"training {what} became NaN/inf at epoch {epoch + 1}, step {step + 1}, {detail}; "
        "check those scenarios' features, or lower --lr"
    )


def _timed(loader: DataLoader) -> Iterator[tuple[dict, float]]:
    """(batch, seconds spent waiting for it)."""
    iterator = iter(loader)
    while True:
        start = time.perf_counter()
        try:
            batch = next(iterator)
        except StopIteration:
            return
        yield batch, time.perf_counter() - start


def train_one_epoch(
    model: nn.Module,
    phase: Phase,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    recipe: Recipe,
    dist: Dist,
    epoch: int,
    bf16: bool = False,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> EpochStats:
    """One pass over this rank's shard; ``on_step(scenarios over all ranks, running losses)``.

    ``model`` is what each step calls: the model (its reference modules), its fast training path
    (``fmae_eval.models.fast.training_forward(model)``, what ``training.train`` passes unless
    ``--reference-step``), or a ``DistributedDataParallel`` of either.
    """
    model.train()
    terms = ("loss", *phase.terms)
    sums = torch.zeros(len(terms), dtype=torch.float64)
    count = 0
    steps = 0
    wait = 0.0
    start = time.perf_counter()
    for step, (batch, waited) in enumerate(_timed(loader)):
        wait += waited
        batch = to_device(batch, dist.device)
        with autocast(dist.device, bf16):
            out = phase.step(model, batch)
        _check_finite(out["loss"], "loss", batch, dist, epoch, step)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        grad_norm = clip_gradients(model, recipe)
        _check_finite(grad_norm, "gradient", batch, dist, epoch, step)  # a NaN input can spare the loss
        optimizer.step()
        steps += 1
        size = len(batch["scenario_id"])
        sums += torch.stack([out[t].detach().double().cpu() for t in terms]) * size
        count += size
        if on_step is not None:
            on_step(size * dist.world_size, {t: float(s) / count for t, s in zip(terms, sums)})
    seconds = time.perf_counter() - start
    totals = dist.all_reduce_sum(torch.cat([sums, torch.tensor([count, wait, seconds], dtype=torch.float64)]))
    n = max(float(totals[len(terms)]), 1.0)
    wait_share = float(totals[len(terms) + 1]) / max(float(totals[len(terms) + 2]), 1e-9)
    losses = {t: float(v) / n for t, v in zip(terms, totals[: len(terms)])}
    return EpochStats(losses, int(totals[len(terms)]), seconds, wait_share, steps)


@torch.no_grad()
def evaluate(model: nn.Module, phase: Phase, loader: DataLoader, dist: Dist, bf16: bool = False,
             forward: Callable[..., Any] | None = None) -> dict[str, float]:
    """Validation means over every rank's shard; ``model`` is the unwrapped module, put in eval mode for it;
    ``forward``: what the phase calls for it (default ``model``; the trainers give its fast eval path,
    ``fmae_eval.models.fast.evaluation_forward``)."""
    was_training = model.training
    model.eval()
    try:
        batches = (to_device(b, dist.device) for b in loader)
        with autocast(dist.device, bf16):
            sums, counts = phase.validate(model if forward is None else forward, batches, dist.device)
    finally:
        model.train(was_training)
    sums = dist.all_reduce_sum(sums)
    counts = dist.all_reduce_sum(counts)
    values = finish_validation(phase, sums, counts)
    if any(math.isnan(v) for v in values.values()):
        raise NonFiniteLossError("validation produced NaN values; check the validation scenarios' features")
    return values
