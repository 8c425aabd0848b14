"""The WOMD task's training: the multi-agent loss on WOMD's steps, and WOMD's metrics in torch.

Loss: the multi-agent model's joint winner-take-all (``trainers/multiagent.py``) over the tracks to
predict (object_category 2 or 3), whatever the number of steps.

Validation metrics (``WOMD_METRIC_COLUMNS``: minADE_8s, minFDE_8s, MR_8s), WOMD's marginal definitions
at the task's last future step (docs/womd-task.md, "Metrics"): each track to predict on its own, its
modes the model's joint worlds. minADE: per mode the mean displacement over the future steps the
track was seen, the smallest over the modes, the mean over the tracks seen at some future step;
minFDE: the displacement at the last step, for the tracks seen there; MR: the share of those with no
mode whose displacement at the last step, rotated into the ground truth's heading there, is within
WOMD's lateral and longitudinal thresholds at 8 s, scaled by the track's current speed (0.5 under
1.4 m/s, 1 over 11 m/s, linear between). The SQL metrics of a predicted run are the same numbers up
to float32 rounding (tests/models/test_womd_model.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from fmae_eval.constants import (
    WOMD_LATERAL_MISS_THRESHOLDS_M,
    WOMD_LONGITUDINAL_MISS_THRESHOLDS_M,
    WOMD_SPEED_SCALE_BOUNDS_MPS,
    WOMD_SPEED_SCALES,
)
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.multiagent import scored_agents
from fmae_eval.tasks import WOMD
from fmae_eval.vocabulary import metric_names
from trainers.multiagent import validate_joint

WOMD_METRIC_COLUMNS = metric_names(WOMD, training=True)  # minADE_8s, minFDE_8s, MR_8s
BEST_METRIC = WOMD_METRIC_COLUMNS[1]


def speed_scale(speed: Tensor) -> Tensor:
    """WOMD's ``SpeedScaleFactor`` of the current speeds (m/s)."""
    (low, high), (low_scale, high_scale) = WOMD_SPEED_SCALE_BOUNDS_MPS, WOMD_SPEED_SCALES
    fraction = ((speed - low) / (high - low)).clamp(0.0, 1.0)
    return low_scale + (high_scale - low_scale) * fraction


@dataclass
class WomdMetricSums:
    """Sums over tracks: ADE (tracks seen at a future step), FDE and misses (tracks seen at the last step)."""

    sums: Tensor  # (3,) float64
    counts: Tensor  # (2,) float64: tracks measured for the ADE, tracks measured at the last step

    @classmethod
    def zeros(cls) -> "WomdMetricSums":
        """Empty sums."""
        return cls(torch.zeros(len(WOMD_METRIC_COLUMNS), dtype=torch.float64), torch.zeros(2, dtype=torch.float64))

    def add_forecast(self, out: dict[str, Tensor], batch: scene.Batch) -> None:
        """Adds the forecasts out["y_hat"] (B, K, N, T, 2) of `batch`'s tracks to predict."""
        y_hat = out["y_hat"].double()
        y = scene.tensor(batch, "y").double()
        valid = scene.future_step_valid(batch)  # (B, N, T)
        scored = scored_agents(batch)
        history = scene.history_steps(batch)
        dist = torch.linalg.vector_norm(y_hat - y.unsqueeze(1), dim=-1)  # (B, K, N, T)
        seen = valid.unsqueeze(1).double()
        ade = ((dist * seen).sum(-1) / seen.sum(-1).clamp_min(1.0)).amin(dim=1)  # (B, N)
        fde = dist[..., -1].amin(dim=1)
        measured = scored & valid.any(dim=-1)
        at_end = scored & valid[..., -1]
        heading = scene.tensor(batch, "x_angles")[..., -1].double()  # the ground truth's at the last step
        scale = speed_scale(scene.tensor(batch, "x_velocity")[..., history - 1].double())  # (B, N)
        offset = y_hat[..., -1, :] - y[..., -1, :].unsqueeze(1)  # (B, K, N, 2)
        cos, sin = torch.cos(heading).unsqueeze(1), torch.sin(heading).unsqueeze(1)
        longitudinal = offset[..., 0] * cos + offset[..., 1] * sin
        lateral = -offset[..., 0] * sin + offset[..., 1] * cos
        matched = ((lateral.abs() <= WOMD_LATERAL_MISS_THRESHOLDS_M[-1] * scale.unsqueeze(1))
                   & (longitudinal.abs() <= WOMD_LONGITUDINAL_MISS_THRESHOLDS_M[-1] * scale.unsqueeze(1)))
        missed = ~matched.any(dim=1) & at_end
        self.sums += torch.stack([ade[measured].sum(), fde[at_end].sum(), missed.sum().double()]).cpu()
        self.counts += torch.stack([measured.sum(), at_end.sum()]).double().cpu()


def validate_womd(model, batches, device: torch.device) -> tuple[Tensor, Tensor]:
    """Sums (val_loss, terms..., ADE, FDE, misses); counts (scenarios, ADE tracks, last-step tracks)."""
    return validate_joint(model, batches, WomdMetricSums.zeros())


def finish(sums: Tensor, counts: Tensor) -> list[float]:
    """The three means from summed (over ranks) sums (3,) and counts (ADE tracks, last-step tracks)."""
    tracks, at_end = max(float(counts[0]), 1.0), max(float(counts[1]), 1.0)
    return [float(sums[0]) / tracks, float(sums[1]) / at_end, float(sums[2]) / at_end]
