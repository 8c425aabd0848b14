"""Shared test helpers: random samples, tiny configurations and the paper's parameter lists."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from fmae_eval.constants import (
    AV2_CURRENT_TIMESTEP_INDEX,
    AV2_HISTORY_NUM_TIMESTEPS,
    AV2_SAMPLING_HZ,
    AV2_SCENARIO_NUM_TIMESTEPS,
    CENTERLINE_NUM_POINTS,
    XY,
)
from fmae_eval.features.constants import (
    COMBINED_TYPE,
    FIRST_NO_FUTURE_TYPE,
    LANE_TYPE_INDEX,
    OBJECT_TYPE_INDEX,
)
from fmae_eval.models import sizes
from fmae_eval.models.constants import LANE_ATTR_CHANNELS, NUM_AGENT_TYPES

DATA = Path(__file__).parent / "data"
OFFICIAL_LISTS = {
    "forecast": DATA / "official_forecast_state_dict.json",
    "pretrain": DATA / "official_mae_state_dict.json",
}

TINY_FORECAST = sizes.forecast_config("tiny")  # the `--size tiny` preset, as the trainer tests use it
TINY_PRETRAIN = sizes.pretrain_config("tiny")
TINY_ENCODER = TINY_FORECAST.encoder


# Ranges of the random test scenes (``random_sample``); any values would do.
_SCENE_EXTENT_M = 60.0  # agents start within +-30 m of the focal agent
_LANE_EXTENT_M = 100.0
_LANE_POINT_SPACING_M = 2.0
_MAX_SPEED_MPS = 10.0
_MIN_SPEED_MPS = 0.5
_SPEED_NOISE_MPS = 0.1
_MAX_YAW_RATE_RADPS = 0.1
_WORLD_EXTENT_M = 1000.0
_MIN_LANE_WIDTH_M = 3.0
_SHARE_LANES_CUT = 0.3  # lanes whose tail leaves the 150 m box
_SHARE_INTERSECTION = 0.2


def _rand(generator: torch.Generator, *shape: int) -> Tensor:
    return torch.rand(shape, generator=generator)


def _randint(generator: torch.Generator, low: int, high: int) -> int:
    return int(torch.randint(low, high, (), generator=generator))


def _lane(generator: torch.Generator, focal_lane: bool) -> tuple[Tensor, Tensor]:
    start = torch.zeros(XY) if focal_lane else (_rand(generator, XY) - 0.5) * _LANE_EXTENT_M
    heading = float(_rand(generator, 1)) * 2.0 * math.pi
    step = torch.tensor([math.cos(heading), math.sin(heading)]) * _LANE_POINT_SPACING_M
    offsets = torch.arange(CENTERLINE_NUM_POINTS, dtype=torch.float32) - CENTERLINE_NUM_POINTS // 2
    points = start + offsets.unsqueeze(-1) * step
    padded = torch.zeros(CENTERLINE_NUM_POINTS, dtype=torch.bool)
    if not focal_lane and float(_rand(generator, 1)) < _SHARE_LANES_CUT:
        padded[_randint(generator, 1, CENTERLINE_NUM_POINTS) :] = True  # the tail leaves the box
    return points.masked_fill(padded.unsqueeze(-1), 0.0), padded


def random_sample(num_agents: int, num_lanes: int, generator: torch.Generator, scenario_id: str = "") -> dict[str, Any]:
    """A valid random sample (``fmae_eval.models.batch`` contract): constant-velocity tracks with gaps,
    straight lanes; the object types follow the feature rules (types from ``FIRST_NO_FUTURE_TYPE`` on
    have no future)."""
    if num_agents < 1:
        raise ValueError("a sample needs at least the focal agent")
    g = generator
    speed = _rand(g, num_agents, 1) * (_MAX_SPEED_MPS - _MIN_SPEED_MPS) + _MIN_SPEED_MPS
    heading = (_rand(g, num_agents, 1) - 0.5) * 2.0 * math.pi
    heading[0] = 0.0  # the focal heading now defines the frame
    center = (_rand(g, num_agents, XY) - 0.5) * _SCENE_EXTENT_M
    center[0] = 0.0
    t = (torch.arange(AV2_SCENARIO_NUM_TIMESTEPS, dtype=torch.float32) - AV2_CURRENT_TIMESTEP_INDEX) / AV2_SAMPLING_HZ  # seconds from now
    yaw_rate = (_rand(g, num_agents, 1) - 0.5) * 2.0 * _MAX_YAW_RATE_RADPS
    angles = heading + yaw_rate * t
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)  # (N, 1, 2)
    positions = center.unsqueeze(1) + direction * (speed * t).unsqueeze(-1)
    velocity = speed.expand(num_agents, AV2_SCENARIO_NUM_TIMESTEPS) + _rand(g, num_agents, AV2_SCENARIO_NUM_TIMESTEPS) * _SPEED_NOISE_MPS

    object_type = torch.randint(0, len(OBJECT_TYPE_INDEX), (num_agents,), generator=g)
    object_type[0] = 0
    padding = torch.zeros(num_agents, AV2_SCENARIO_NUM_TIMESTEPS, dtype=torch.bool)
    for i in range(1, num_agents):
        padding[i, : _randint(g, 0, AV2_CURRENT_TIMESTEP_INDEX + 1)] = True  # appears late; always seen now
        padding[i, _randint(g, AV2_CURRENT_TIMESTEP_INDEX + 1, AV2_SCENARIO_NUM_TIMESTEPS + 1) :] = True  # may leave early
        if int(object_type[i]) >= FIRST_NO_FUTURE_TYPE:
            padding[i, AV2_CURRENT_TIMESTEP_INDEX + 1 :] = True
    positions = positions.masked_fill(padding.unsqueeze(-1), 0.0)
    angles = angles.masked_fill(padding, 0.0)
    velocity = velocity.masked_fill(padding, 0.0)

    hist, hist_pad = positions[:, :AV2_HISTORY_NUM_TIMESTEPS], padding[:, :AV2_HISTORY_NUM_TIMESTEPS]
    x = torch.zeros(num_agents, AV2_HISTORY_NUM_TIMESTEPS, XY)
    both = ~(hist_pad[:, 1:] | hist_pad[:, :-1])
    x[:, 1:] = torch.where(both.unsqueeze(-1), hist[:, 1:] - hist[:, :-1], 0.0)
    speed_diff = torch.zeros(num_agents, AV2_HISTORY_NUM_TIMESTEPS)
    hist_speed = velocity[:, :AV2_HISTORY_NUM_TIMESTEPS]
    speed_diff[:, 1:] = torch.where(both, hist_speed[:, 1:] - hist_speed[:, :-1], 0.0)
    future_ok = ~padding[:, AV2_HISTORY_NUM_TIMESTEPS:] & ~padding[:, AV2_CURRENT_TIMESTEP_INDEX : AV2_CURRENT_TIMESTEP_INDEX + 1]
    now = positions[:, AV2_CURRENT_TIMESTEP_INDEX : AV2_CURRENT_TIMESTEP_INDEX + 1]
    y = torch.where(future_ok.unsqueeze(-1), positions[:, AV2_HISTORY_NUM_TIMESTEPS:] - now, 0.0)

    combined = torch.tensor(COMBINED_TYPE)[object_type]
    category = torch.randint(0, NUM_AGENT_TYPES, (num_agents,), generator=g)
    x_attr = torch.stack([object_type, category, combined], dim=-1).to(torch.uint8)

    lanes = [_lane(g, focal_lane=(j == 0)) for j in range(num_lanes)]
    lane_positions = torch.stack([p for p, _ in lanes]) if lanes else torch.zeros(0, CENTERLINE_NUM_POINTS, XY)
    lane_padding = torch.stack([m for _, m in lanes]) if lanes else torch.zeros(0, CENTERLINE_NUM_POINTS, dtype=torch.bool)
    mid = CENTERLINE_NUM_POINTS // 2  # points 9 and 10
    lane_centers = (lane_positions[:, mid - 1] + lane_positions[:, mid]) / 2.0
    delta = lane_positions[:, mid] - lane_positions[:, mid - 1]
    lane_type = torch.randint(0, len(LANE_TYPE_INDEX), (num_lanes,), generator=g).float()
    width = _MIN_LANE_WIDTH_M + _rand(g, num_lanes)
    intersection = (_rand(g, num_lanes) < _SHARE_INTERSECTION).float()
    lane_attr = torch.stack([lane_type, width, intersection], dim=-1).reshape(num_lanes, LANE_ATTR_CHANNELS)

    return {
        "x": x,
        "y": y,
        "x_attr": x_attr,
        "x_positions": hist.clone(),
        "x_centers": positions[:, AV2_CURRENT_TIMESTEP_INDEX].clone(),
        "x_angles": angles,
        "x_velocity": velocity,
        "x_velocity_diff": speed_diff,
        "x_padding_mask": padding,
        "lane_positions": lane_positions,
        "lane_centers": lane_centers,
        "lane_angles": torch.atan2(delta[:, 1], delta[:, 0]),
        "lane_attr": lane_attr,
        "lane_padding_mask": lane_padding,
        "origin": (_rand(g, XY) - 0.5) * _WORLD_EXTENT_M,
        "theta": (_rand(g, 1)[0] - 0.5) * 2.0 * math.pi,
        "scenario_id": scenario_id or f"random-{num_agents}-{num_lanes}",
    }


def official_shapes(kind: str) -> dict[str, list[int]]:
    return json.loads(OFFICIAL_LISTS[kind].read_text())


def random_state_dict(kind: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with the names and shapes of the paper's checkpoint of ``kind``."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape in official_shapes(kind).items():
        if name.endswith("num_batches_tracked"):
            out[name] = torch.tensor(1234, dtype=torch.long)
        elif name.endswith("running_var"):
            out[name] = torch.rand(shape, generator=g) + 0.5
        else:
            out[name] = torch.randn(shape, generator=g)
    return out


def lightning_checkpoint(state_dict: dict[str, torch.Tensor]) -> dict:
    """A dict shaped like a PyTorch Lightning checkpoint of the paper's trainer."""
    return {
        "epoch": 59,
        "global_step": 12345,
        "pytorch-lightning_version": "2.0.2",
        "state_dict": {f"net.{k}": v for k, v in state_dict.items()},
        "hyper_parameters": {"lr": 0.001, "weight_decay": 1e-4, "epochs": 60},
        "optimizer_states": [],
        "lr_schedulers": [],
    }
