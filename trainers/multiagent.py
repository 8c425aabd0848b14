"""The multi-agent task's training: its loss, its validation metrics in torch, its phase.

Loss (the paper code's multi-agent trainer, ``trainer_forecast_ma.py``): joint winner-take-all.
The best world of a scenario is the joint mode with the smallest average L2 error over the
scored agents' observed future steps; ``reg_loss`` is smooth-L1 of that world's trajectories of
every real agent at its observed future steps (scored or not, as the paper's code does);
``cls_loss`` is the cross-entropy of the world logits against the best world.

Validation metrics, per scenario then averaged (``MULTIAGENT_METRIC_COLUMNS``), as the Argoverse 2
multi-agent leaderboard defines them with av2's ``compute_world_fde`` / ``compute_world_ade`` /
``compute_world_misses`` (tested against them): the best world is the one with the smallest
average FDE over the scored agents; AvgMinFDE6 is that average, AvgMinADE6 the average ADE of
the same world, ActorMR6 the share of scored agents (over all scenarios) whose FDE in it is
over ``AV2_MISS_THRESHOLD_M``. (The paper code's own AvgMinADE takes the world of least ADE
instead.) A scored agent with unobserved future steps (AV2 scores fully observed ones) is
measured like the single-agent metrics: ADE over its observed steps, FDE at the last one; one
without any observed future step is not scored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F

from fmae_eval.constants import AV2_MISS_THRESHOLD_M
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.multiagent import scored_agents
from fmae_eval.tasks import MULTI_AGENT
from fmae_eval.vocabulary import metric_names
from trainers.metrics import mode_errors

MULTIAGENT_LOSS_TERMS = ("reg_loss", "cls_loss")
MULTIAGENT_METRIC_COLUMNS = metric_names(MULTI_AGENT, training=True)  # AvgMinADE6, AvgMinFDE6, ActorMR6
BEST_METRIC = "AvgMinFDE6"


def scored_future(batch: scene.Batch) -> Tensor:
    """(B, N, 60) True at the observed future steps of the scored agents."""
    return scene.future_step_valid(batch) & scored_agents(batch).unsqueeze(-1)


def best_world(y_hat: Tensor, y: Tensor, valid: Tensor) -> Tensor:
    """(B,) the joint mode with the smallest mean L2 error over the ``valid`` steps (B, N, T) of all agents.

    y_hat (B, K, N, T, 2), y (B, N, T, 2). A scene with no valid step gets world 0.
    """
    dist = torch.linalg.vector_norm(y_hat - y.unsqueeze(1), dim=-1)  # (B, K, N, T)
    weight = valid.unsqueeze(1).to(dist.dtype)
    return ((dist * weight).sum(dim=(-1, -2)) / weight.sum(dim=(-1, -2)).clamp_min(1.0)).argmin(dim=-1)


def multiagent_loss(out: dict[str, Tensor], batch: scene.Batch) -> dict[str, Tensor]:
    """``loss`` (with grad) = reg + cls; the two terms detached."""
    y_hat, pi = out["y_hat"], out["pi"]
    y = scene.tensor(batch, "y").to(y_hat.dtype)
    best = best_world(y_hat.detach(), y, scored_future(batch))
    rows = torch.arange(y_hat.shape[0], device=y_hat.device)
    observed = scene.future_step_valid(batch) & scene.agent_valid(batch).unsqueeze(-1)
    chosen = y_hat[rows, best]  # (B, N, T, 2)
    if bool(observed.any()):
        reg_loss = F.smooth_l1_loss(chosen[observed], y[observed])
    else:
        reg_loss = chosen.sum() * 0.0  # keeps the head in the graph
    cls_loss = F.cross_entropy(pi, best)
    loss = reg_loss + cls_loss
    return {"loss": loss, "reg_loss": reg_loss.detach(), "cls_loss": cls_loss.detach()}


def world_errors(y_hat: Tensor, y: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Per agent and world ADE and FDE: y_hat (B, K, N, T, 2), y (B, N, T, 2), valid (B, N, T) -> (B, N, K) each."""
    batch, modes, agents, steps, _ = y_hat.shape
    flat = y_hat.permute(0, 2, 1, 3, 4).reshape(batch * agents, modes, steps, 2)
    ade, fde = mode_errors(flat, y.reshape(batch * agents, steps, 2), valid.reshape(batch * agents, steps))
    return ade.view(batch, agents, modes), fde.view(batch, agents, modes)


@dataclass
class MultiAgentMetricSums:
    """Sums over scored scenarios (AvgMinADE6, AvgMinFDE6) and scored agents (ActorMR6); ranks add them."""

    sums: Tensor  # (3,) float64: AvgMinADE6, AvgMinFDE6 summed over scenarios, misses summed over agents
    counts: Tensor  # (2,) float64: scored scenarios, scored agents

    @classmethod
    def zeros(cls) -> "MultiAgentMetricSums":
        """Empty sums: zero metrics and counts."""
        return cls(torch.zeros(len(MULTIAGENT_METRIC_COLUMNS), dtype=torch.float64),
                   torch.zeros(2, dtype=torch.float64))

    def add(self, y_hat: Tensor, y: Tensor, valid: Tensor, scored: Tensor) -> None:
        """y_hat (B, K, N, T, 2), y (B, N, T, 2), valid (B, N, T) observed steps, scored (B, N)."""
        measured = scored & valid.any(dim=-1)  # (B, N)
        ade, fde = world_errors(y_hat.float(), y.float(), valid)
        weight = measured.unsqueeze(-1).float()
        agents = measured.sum(dim=-1)  # (B,)
        has = agents > 0
        denominator = agents.clamp_min(1).float().unsqueeze(-1)
        world_ade = (ade * weight).sum(dim=1) / denominator  # (B, K)
        world_fde = (fde * weight).sum(dim=1) / denominator
        best = world_fde.argmin(dim=-1)
        rows = torch.arange(best.shape[0], device=best.device)
        missed = (fde[rows, :, best] > AV2_MISS_THRESHOLD_M) & measured  # (B, N)
        self.sums += torch.stack([(world_ade[rows, best] * has).sum(), (world_fde[rows, best] * has).sum(),
                                  missed.sum().float()]).double().cpu()
        self.counts += torch.stack([has.sum(), measured.sum()]).double().cpu()

    def add_forecast(self, out: dict[str, Tensor], batch: scene.Batch) -> None:
        """Adds the joint forecast of `batch` (out["y_hat"]) against the scored agents' ground truth."""
        self.add(out["y_hat"], scene.tensor(batch, "y"), scene.future_step_valid(batch), scored_agents(batch))

    def means(self) -> list[float]:
        """[AvgMinADE6, AvgMinFDE6, ActorMR6]: the first two per scenario, the miss rate per agent."""
        scenarios, agents = (max(float(c), 1.0) for c in self.counts)
        return [float(self.sums[0]) / scenarios, float(self.sums[1]) / scenarios, float(self.sums[2]) / agents]


def multiagent_step(model, batch: dict) -> dict[str, Tensor]:
    """The multi-agent loss terms of `model` on `batch`."""
    return multiagent_loss(model(batch), batch)


def validate_multiagent(model, batches, device: torch.device) -> tuple[Tensor, Tensor]:
    """Sums (val_loss, terms..., scenario sums of AvgMinADE6 / AvgMinFDE6, misses); counts (scenarios,
    scored scenarios, scored agents)."""
    return validate_joint(model, batches, MultiAgentMetricSums.zeros())


def validate_joint(model, batches, metrics) -> tuple[Tensor, Tensor]:
    """The validation of a joint head: sums (val_loss, the joint loss's terms..., then `metrics.sums`) and
    counts (scenarios, then `metrics.counts`), `metrics` being the task's zeroed metric sums (its
    `add_forecast(out, batch)` adds a batch's forecasts)."""
    losses = torch.zeros(1 + len(MULTIAGENT_LOSS_TERMS), dtype=torch.float64)
    count = torch.zeros((), dtype=torch.float64)
    for batch in batches:
        out = model(batch)
        size = len(batch["scenario_id"])
        step = multiagent_loss(out, batch)
        losses += torch.stack([step["loss"].detach().double().cpu(),
                               *(step[t].double().cpu() for t in MULTIAGENT_LOSS_TERMS)]) * size
        count += size
        metrics.add_forecast(out, batch)
    return torch.cat([losses, metrics.sums]), torch.cat([count.view(1), metrics.counts])


def finish(sums: Tensor, counts: Tensor) -> list[float]:
    """The three metric means from summed (over ranks) metric sums (3,) and counts (scored scenarios, agents)."""
    scenarios, agents = max(float(counts[0]), 1.0), max(float(counts[1]), 1.0)
    return [float(sums[0]) / scenarios, float(sums[1]) / scenarios, float(sums[2]) / agents]
