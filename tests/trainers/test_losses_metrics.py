"""The forecasting loss worked by hand, and the metrics against av2's functions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval.metrics import (
    compute_ade,
    compute_fde,
    compute_is_missed_prediction,
)

from fmae_eval.constants import AV2_MISS_THRESHOLD_M
from fmae_eval.models.batch import collate
from tests.models.helpers import random_sample
from trainers.losses import best_mode, forecast_loss
from trainers.metrics import MetricSums, mode_errors

T = 60
K = 6


def test_metrics_agree_with_av2() -> None:
    g = torch.Generator().manual_seed(3)
    y = torch.cumsum(torch.rand(4, T, 2, generator=g), dim=1)
    y_hat = y.unsqueeze(1) + torch.randn(4, K, T, 2, generator=g) * torch.tensor([0.3, 1.0, 2.0, 4.0, 0.5, 3.0]).view(1, K, 1, 1)
    pi = torch.randn(4, K, generator=g)
    sums = MetricSums.zeros()
    sums.add(y_hat, pi, y, torch.ones(4, T, dtype=torch.bool))
    got = sums.as_dict()
    expect = {k: 0.0 for k in got}
    for b in range(4):
        forecasts, gt = y_hat[b].numpy().astype(np.float64), y[b].numpy().astype(np.float64)
        ade, fde = compute_ade(forecasts, gt), compute_fde(forecasts, gt)
        missed = compute_is_missed_prediction(forecasts, gt, miss_threshold_m=AV2_MISS_THRESHOLD_M)
        top, best = int(pi[b].argmax()), int(np.argmin(fde))
        for key, value in (("minADE1", ade[top]), ("minFDE1", fde[top]), ("MR1", missed[top]),
                           ("minADE6", ade[best]), ("minFDE6", fde[best]), ("MR6", missed[best])):
            expect[key] += float(value) / 4
    assert got == pytest.approx(expect, rel=1e-5)


def test_metrics_by_hand_lateral_offsets() -> None:
    # modes are the ground truth shifted sideways by 3, 1, 2.5, 4, 6, 0.5 m: ADE = FDE = the shift
    shifts = torch.tensor([3.0, 1.0, 2.5, 4.0, 6.0, 0.5])
    y = torch.stack([torch.arange(1, T + 1) * 0.5, torch.zeros(T)], dim=-1).unsqueeze(0)
    y_hat = y.unsqueeze(1).repeat(1, K, 1, 1)
    y_hat[..., 1] += shifts.view(1, K, 1)
    pi = torch.tensor([[0.0, 0.0, 0.0, 5.0, 0.0, 0.0]])  # most likely: the 4 m mode
    sums = MetricSums.zeros()
    sums.add(y_hat, pi, y, torch.ones(1, T, dtype=torch.bool))
    assert sums.as_dict() == pytest.approx(
        {"minADE1": 4.0, "minFDE1": 4.0, "MR1": 1.0, "minADE6": 0.5, "minFDE6": 0.5, "MR6": 0.0})


def test_unobserved_future_steps_are_left_out() -> None:
    y = torch.zeros(1, T, 2)
    y_hat = torch.zeros(1, 1, T, 2)
    y_hat[0, 0, 40:, 0] = 10.0  # wrong only where the track is unobserved
    valid = torch.ones(1, T, dtype=torch.bool)
    valid[0, 40:] = False
    ade, fde = mode_errors(y_hat, y, valid)
    assert float(ade) == 0.0 and float(fde) == 0.0


def test_winner_take_all_loss_by_hand() -> None:
    batch = collate([random_sample(3, 2, torch.Generator().manual_seed(0), "a")])
    y = batch["y"]
    focal = y[:, 0]
    y_hat = focal.unsqueeze(1).repeat(1, K, 1, 1)
    y_hat[..., 0] += torch.tensor([3.0, 1.0, 2.0, 4.0, 5.0, 6.0]).view(1, K, 1)  # mode 1 is closest
    assert best_mode(y_hat, focal).tolist() == [1]
    others = y[:, 1:].clone()
    valid = ~batch["x_padding_mask"][:, 1:, 50:]
    others[valid] += 2.0  # every valid coordinate 2 m off: smooth-L1 = 2 - 0.5
    others[~valid] = 100.0  # unobserved steps do not count
    out = {"y_hat": y_hat, "pi": torch.zeros(1, K), "y_hat_others": others}
    losses = forecast_loss(out, batch)
    # best mode 1 m off in x only: smooth-L1 0.5 on half the coordinates
    assert float(losses["reg_loss"]) == pytest.approx(0.25)
    assert float(losses["cls_loss"]) == pytest.approx(math.log(K))
    assert float(losses["others_loss"]) == pytest.approx(1.5)
    assert float(losses["loss"]) == pytest.approx(0.25 + math.log(K) + 1.5)

