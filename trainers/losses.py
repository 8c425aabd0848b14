"""The forecasting loss of fine-tuning and training from scratch (the paper's, equal weights).

Winner-take-all over the focal agent's modes: the best mode is the one with the
smallest summed L2 distance to the ground truth over the 60 future steps.
``reg_loss`` is smooth-L1 of the best mode, ``cls_loss`` the cross-entropy of
the mode logits against the best mode, ``others_loss`` smooth-L1 of the other
agents' single-mode forecasts over the future steps where they are observed.
The pre-training losses come from ``PretrainModel`` itself.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.nets import scene

LOSS_TERMS = ("reg_loss", "cls_loss", "others_loss")


def best_mode(y_hat: Tensor, y: Tensor) -> Tensor:
    """(B,) index of the mode with the smallest summed L2 error; y_hat (B, K, T, 2), y (B, T, 2)."""
    return torch.linalg.vector_norm(y_hat - y.unsqueeze(1), dim=-1).sum(dim=-1).argmin(dim=-1)


def forecast_loss(out: dict[str, Tensor], batch: scene.Batch) -> dict[str, Tensor]:
    """``loss`` (with grad) = reg + cls + others; the three terms detached."""
    y_hat, pi = out["y_hat"], out["pi"]
    y = scene.tensor(batch, "y")
    focal_y = y[:, FOCAL_AGENT].to(y_hat.dtype)
    best = best_mode(y_hat.detach(), focal_y)
    rows = torch.arange(y_hat.shape[0], device=y_hat.device)
    reg_loss = F.smooth_l1_loss(y_hat[rows, best], focal_y)
    cls_loss = F.cross_entropy(pi, best)

    others_valid = scene.future_step_valid(batch)[:, FOCAL_AGENT + 1 :]
    others_hat = out["y_hat_others"]
    if bool(others_valid.any()):
        others_loss = F.smooth_l1_loss(others_hat[others_valid], y[:, FOCAL_AGENT + 1 :][others_valid].to(others_hat.dtype))
    else:
        others_loss = others_hat.sum() * 0.0  # keeps the dense head in the graph
    loss = reg_loss + cls_loss + others_loss
    return {"loss": loss, "reg_loss": reg_loss.detach(), "cls_loss": cls_loss.detach(),
            "others_loss": others_loss.detach()}
