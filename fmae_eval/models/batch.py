"""The sample and batch contract between feature extraction and the models.

One **sample** is one scenario in its local frame (CONVENTIONS.md), a dict:

Agents (N >= 1, the focal track first):

=================  ==============  =======  ==========================================
key                shape           dtype    meaning
=================  ==============  =======  ==========================================
x                  (N, 50, 2)      float32  step-to-step displacement, 0 where either step is padded
y                  (N, 60, 2)      float32  p[t] - p[49], t = 50..109, 0 where padded
x_attr             (N, 3)          uint8    [type index, object category, combined type]
x_positions        (N, 50, 2)      float32  local positions, steps 0..49
x_centers          (N, 2)          float32  local position at step 49
x_angles           (N, 110)        float32  heading relative to the focal heading at step 49
x_velocity         (N, 110)        float32  speed |v|
x_velocity_diff    (N, 50)         float32  speed[t] - speed[t-1], 0 where either is padded
x_padding_mask     (N, 110)        bool     True where the track has no state at that step
=================  ==============  =======  ==========================================

Lanes (M >= 0):

=================  ==============  =======  ==========================================
lane_positions     (M, 20, 2)      float32  centerline points, local frame, (0, 0) where padded
lane_centers       (M, 2)          float32  mean of points 9 and 10
lane_angles        (M,)            float32  atan2 of point 10 - point 9
lane_attr          (M, 3)          float32  [lane type, width, is_intersection]
lane_padding_mask  (M, 20)         bool     True where a point is outside the 150 m box
=================  ==============  =======  ==========================================

Scene: ``origin`` (2,) float32 (world position of the local origin), ``theta``
() float32 (world heading of the local x axis), ``scenario_id`` (str). Any
other key is carried through ``collate`` as a per-sample list.

A **batch** (``collate``) holds the agent keys as (B, N_max, ...) and the lane
keys as (B, M_max, ...) (M_max at least 1), padded entries filled with 0 and
their masks True everywhere; plus ``x_key_padding_mask`` (B, N_max) bool =
all 110 steps masked, ``lane_key_padding_mask`` (B, M_max) bool = all 20
points masked, ``num_actors`` and ``num_lanes`` (B,) int64, ``origin``
(B, 2), ``theta`` (B,), ``scenario_id`` list[str].
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from fmae_eval.constants import (
    AV2_CURRENT_TIMESTEP_INDEX,
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_HISTORY_NUM_TIMESTEPS,
    AV2_SAMPLING_HZ,
    AV2_SCENARIO_NUM_TIMESTEPS,
    CENTERLINE_NUM_POINTS,
    XY,
)
from fmae_eval.models.constants import AGENT_ATTR_CHANNELS, LANE_ATTR_CHANNELS, NUM_AGENT_TYPES

AGENT_FIELDS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "x": ((AV2_HISTORY_NUM_TIMESTEPS, XY), torch.float32),
    "y": ((AV2_FUTURE_NUM_TIMESTEPS, XY), torch.float32),
    "x_attr": ((AGENT_ATTR_CHANNELS,), torch.uint8),
    "x_positions": ((AV2_HISTORY_NUM_TIMESTEPS, XY), torch.float32),
    "x_centers": ((XY,), torch.float32),
    "x_angles": ((AV2_SCENARIO_NUM_TIMESTEPS,), torch.float32),
    "x_velocity": ((AV2_SCENARIO_NUM_TIMESTEPS,), torch.float32),
    "x_velocity_diff": ((AV2_HISTORY_NUM_TIMESTEPS,), torch.float32),
    "x_padding_mask": ((AV2_SCENARIO_NUM_TIMESTEPS,), torch.bool),
}
"""Per-agent keys: shape after the leading agent dimension, and dtype."""

LANE_FIELDS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "lane_positions": ((CENTERLINE_NUM_POINTS, XY), torch.float32),
    "lane_centers": ((XY,), torch.float32),
    "lane_angles": ((), torch.float32),
    "lane_attr": ((LANE_ATTR_CHANNELS,), torch.float32),
    "lane_padding_mask": ((CENTERLINE_NUM_POINTS,), torch.bool),
}
"""Per-lane keys: shape after the leading lane dimension, and dtype."""

SCENE_FIELDS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "origin": ((XY,), torch.float32),
    "theta": ((), torch.float32),
}
"""Per-scenario tensor keys, stacked by ``collate``."""

MIN_BATCH_LANES = 1  # a batch always has a lane slot, so no tensor has a zero-size lane dimension

OBJECT_TYPE_COUNT = 10  # vehicle .. unknown (CONVENTIONS.md)
LANE_TYPE_COUNT = 3  # VEHICLE, BIKE, BUS
FIRST_NO_FUTURE_TYPE = 5  # object types 5..9 have their whole future padded
COMBINED_TYPE = (0, 1, 2, 2, 0, 3, 3, 3, 3, 3)  # object type index -> combined type


class SampleError(ValueError):
    """A sample does not follow the contract; the message names the scenario and key."""


def validate_sample(sample: Mapping[str, Any]) -> tuple[int, int]:
    """Check keys, shapes and dtypes; return (num_agents, num_lanes)."""
    name = sample.get("scenario_id", "<unnamed scenario>")
    counts = []
    for fields, what in ((AGENT_FIELDS, "agents"), (LANE_FIELDS, "lanes")):
        count = None
        for key, (shape, dtype) in fields.items():
            value = sample.get(key)
            if not isinstance(value, Tensor):
                raise SampleError(f"scenario {name}: {key} is missing or not a tensor")
            if count is None:
                count = value.shape[0] if value.ndim else -1
            if tuple(value.shape) != (count, *shape):
                raise SampleError(
                    f"scenario {name}: {key} has shape {tuple(value.shape)}, expected ({what}={count}, {shape})"
                )
            if value.dtype != dtype:
                raise SampleError(f"scenario {name}: {key} has dtype {value.dtype}, expected {dtype}")
        counts.append(count)
    for key, (shape, dtype) in SCENE_FIELDS.items():
        value = sample.get(key)
        if not isinstance(value, Tensor) or tuple(value.shape) != shape or value.dtype != dtype:
            raise SampleError(f"scenario {name}: {key} must be a {dtype} tensor of shape {shape}")
    num_agents, num_lanes = counts
    if num_agents < 1:
        raise SampleError(f"scenario {name}: no agents (the focal track must be first)")
    return num_agents, num_lanes


def _pad(values: Sequence[Tensor], length: int, fill: bool | float) -> Tensor:
    first = values[0]
    out = torch.full((len(values), length, *first.shape[1:]), fill, dtype=first.dtype)
    for i, value in enumerate(values):
        out[i, : value.shape[0]] = value
    return out


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Pad agents and lanes to the largest counts; padded entries fully masked."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    counts = [validate_sample(s) for s in samples]
    num_agents = max(n for n, _ in counts)
    num_lanes = max(MIN_BATCH_LANES, max(m for _, m in counts))
    batch: dict[str, Any] = {}
    for fields, length in ((AGENT_FIELDS, num_agents), (LANE_FIELDS, num_lanes)):
        for key, (_, dtype) in fields.items():
            fill = True if dtype == torch.bool else 0
            batch[key] = _pad([s[key] for s in samples], length, fill)
    batch["x_key_padding_mask"] = batch["x_padding_mask"].all(dim=-1)
    batch["lane_key_padding_mask"] = batch["lane_padding_mask"].all(dim=-1)
    batch["num_actors"] = torch.tensor([n for n, _ in counts], dtype=torch.long)
    batch["num_lanes"] = torch.tensor([m for _, m in counts], dtype=torch.long)
    for key in SCENE_FIELDS:
        batch[key] = torch.stack([s[key] for s in samples])
    known = set(AGENT_FIELDS) | set(LANE_FIELDS) | set(SCENE_FIELDS)
    for key in sorted({k for s in samples for k in s} - known):
        batch[key] = [s.get(key) for s in samples]
    return batch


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
    """A valid random sample (for tests): constant-velocity tracks with gaps, straight lanes."""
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

    object_type = torch.randint(0, OBJECT_TYPE_COUNT, (num_agents,), generator=g)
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
    lane_type = torch.randint(0, LANE_TYPE_COUNT, (num_lanes,), generator=g).float()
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
