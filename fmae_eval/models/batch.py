"""The sample and batch contract between feature extraction and the models.

This is its one definition: ``AGENT_FIELDS``, ``LANE_FIELDS`` and ``SCENE_FIELDS``
below are what ``validate_sample`` checks, what ``collate`` pads, and what feature
extraction (``fmae_eval.features.sample``) builds samples and its cache layout from.

One **sample** is one scenario in its local frame (docs/CONVENTIONS.md), a dict:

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

from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from fmae_eval.constants import (
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_HISTORY_NUM_TIMESTEPS,
    CENTERLINE_NUM_POINTS,
    XY,
)
from fmae_eval.models.constants import AGENT_ATTR_CHANNELS, LANE_ATTR_CHANNELS


def agent_fields(history: int = AV2_HISTORY_NUM_TIMESTEPS,
                 future: int = AV2_FUTURE_NUM_TIMESTEPS) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """The per-agent keys of a task whose scenarios have `history` + `future` steps (the current step
    the last of the history): shape after the leading agent dimension, and dtype. The defaults are
    Argoverse 2's (50 + 60); a WOMD sample has 11 + 80 (``Task.history_steps``, ``Task.future_steps``)."""
    return {
        "x": ((history, XY), torch.float32),
        "y": ((future, XY), torch.float32),
        "x_attr": ((AGENT_ATTR_CHANNELS,), torch.uint8),
        "x_positions": ((history, XY), torch.float32),
        "x_centers": ((XY,), torch.float32),
        "x_angles": ((history + future,), torch.float32),
        "x_velocity": ((history + future,), torch.float32),
        "x_velocity_diff": ((history,), torch.float32),
        "x_padding_mask": ((history + future,), torch.bool),
    }


AGENT_FIELDS: dict[str, tuple[tuple[int, ...], torch.dtype]] = agent_fields()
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


class SampleError(ValueError):
    """A sample does not follow the contract; the message names the scenario and key."""


def sample_steps(sample: Mapping[str, Any]) -> tuple[int, int]:
    """(history, future) steps of a sample or batch, from its ``x`` and ``y`` (Argoverse 2's when it
    has neither as a tensor, so ``validate_sample`` names the key that is missing)."""
    x, y = sample.get("x"), sample.get("y")
    if isinstance(x, Tensor) and isinstance(y, Tensor) and x.ndim >= 2 and y.ndim >= 2:
        return int(x.shape[-2]), int(y.shape[-2])
    return AV2_HISTORY_NUM_TIMESTEPS, AV2_FUTURE_NUM_TIMESTEPS


def validate_sample(sample: Mapping[str, Any]) -> tuple[int, int]:
    """Check keys, shapes and dtypes; return (num_agents, num_lanes)."""
    name = sample.get("scenario_id", "<unnamed scenario>")
    counts: list[int] = []
    for fields, what in ((agent_fields(*sample_steps(sample)), "agents"), (LANE_FIELDS, "lanes")):
        count: int | None = None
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
        assert count is not None  # every field group has at least one key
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
    layouts = {sample_steps(s) for s in samples}
    if len(layouts) > 1:
        raise SampleError(f"samples of different step layouts (history, future) {sorted(layouts)} in one batch")
    num_agents = max(n for n, _ in counts)
    num_lanes = max(MIN_BATCH_LANES, max(m for _, m in counts))
    batch: dict[str, Any] = {}
    for fields, length in ((agent_fields(*layouts.pop()), num_agents), (LANE_FIELDS, num_lanes)):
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
