"""Validation metrics of the focal agent's forecast, in torch, summed so ranks can add them.

Named as the leaderboard's (``fmae_eval.metrics.DISPLACEMENT_METRIC_COLUMNS``: minADE1 .. MR6).

Definitions follow av2's ``compute_ade`` / ``compute_fde`` /
``compute_is_missed_prediction`` (tested against them):

- ADE of a mode: mean L2 error over the future steps; FDE: L2 error at the last step.
- K=1: the mode with the highest probability (largest logit).
- K=6: the mode with the smallest FDE ("best"); minADE6 is that mode's ADE.
- A miss: FDE > ``AV2_MISS_THRESHOLD_M``; MR is the share of missed scenarios.

Where the focal future has unobserved steps (never in AV2, whose focal track
is observed throughout), ADE averages the observed steps and FDE uses the last
observed one; a scenario with no observed future step is not scored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from fmae_eval.constants import AV2_MISS_THRESHOLD_M
from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS
from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.nets import scene


def mode_errors(y_hat: Tensor, y: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """ADE and FDE of every mode: y_hat (B, K, T, 2), y (B, T, 2), valid (B, T) -> two (B, K)."""
    dist = torch.linalg.vector_norm(y_hat.float() - y.float().unsqueeze(1), dim=-1)  # (B, K, T)
    weight = valid.float().unsqueeze(1)
    ade = (dist * weight).sum(-1) / weight.sum(-1).clamp_min(1.0)
    steps = torch.arange(valid.shape[-1], device=valid.device)
    last = torch.where(valid, steps, -1).max(dim=-1).values.clamp_min(0)  # (B,) last observed step
    fde = dist.gather(-1, last.view(-1, 1, 1).expand(-1, dist.shape[1], 1)).squeeze(-1)
    return ade, fde


@dataclass
class MetricSums:
    """Sums of per-scenario metrics over scored scenarios; ``add`` batches, ``reduce`` across ranks."""

    sums: Tensor  # (len(DISPLACEMENT_METRIC_COLUMNS),) float64
    count: Tensor  # () float64

    @classmethod
    def zeros(cls) -> "MetricSums":
        """Empty sums: zero metrics and count."""
        return cls(torch.zeros(len(DISPLACEMENT_METRIC_COLUMNS), dtype=torch.float64), torch.zeros((), dtype=torch.float64))

    def add(self, y_hat: Tensor, pi: Tensor, y: Tensor, valid: Tensor) -> None:
        """y_hat (B, K, T, 2), pi (B, K), focal ground truth y (B, T, 2), valid (B, T)."""
        scored = valid.any(dim=-1)
        ade, fde = mode_errors(y_hat, y, valid)
        rows = torch.arange(ade.shape[0], device=ade.device)
        top = pi.argmax(dim=-1)
        best = fde.argmin(dim=-1)
        ade1, fde1 = ade[rows, top], fde[rows, top]
        ade6, fde6 = ade[rows, best], fde[rows, best]
        per_scenario = torch.stack(
            [ade1, fde1, (fde1 > AV2_MISS_THRESHOLD_M).float(), ade6, fde6, (fde6 > AV2_MISS_THRESHOLD_M).float()], dim=-1
        )
        self.sums += (per_scenario * scored.unsqueeze(-1)).sum(0).double().cpu()
        self.count += scored.sum().double().cpu()

    def add_forecast(self, out: dict[str, Tensor], batch: scene.Batch) -> None:
        """Adds the focal agent's forecast of `batch` (out["y_hat"], out["pi"]) against its ground truth."""
        y = scene.tensor(batch, "y")[:, FOCAL_AGENT]
        valid = scene.future_step_valid(batch)[:, FOCAL_AGENT]
        self.add(out["y_hat"], out["pi"], y, valid)

    def as_dict(self) -> dict[str, float]:
        """The mean of each DISPLACEMENT_METRIC_COLUMNS metric over the scenarios added (0 for none)."""
        n = max(float(self.count), 1.0)
        return {name: float(v) / n for name, v in zip(DISPLACEMENT_METRIC_COLUMNS, self.sums)}

