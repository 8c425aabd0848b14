"""One featurised scenario: its tensors, how they are packed into a cache blob, and its errors.

The sample contract is the one of ``fmae_eval.models.batch`` (which pads samples into
batches): per-agent keys with N agents, the focal track first; per-lane keys with M lanes;
``origin``/``theta`` scene tensors; plus ``scenario_id``, ``city`` and ``track_ids`` (agent order).

In the cache all tensors of a scenario are one BLOB: the raw little-endian bytes of each
array of `TENSOR_LAYOUT`, one after the other. Shapes follow from (N, M), which are stored
beside it; the float32 arrays come first so every array starts 4-byte aligned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fmae_eval.errors import FmaeError
from fmae_eval.constants import (
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_HISTORY_NUM_TIMESTEPS,
    AV2_SCENARIO_NUM_TIMESTEPS,
    CENTERLINE_NUM_POINTS,
    XY,
)

AGENT_ATTR_CHANNELS = 3  # [type index, object category, combined type]
LANE_ATTR_CHANNELS = 3  # [lane type, width, is_intersection]

SCENE_DTYPE = torch.float32
"""dtype of ``origin`` and ``theta`` in a sample, as ``fmae_eval.models.batch.SCENE_FIELDS`` requires.
The cache keeps both in float64 (``origin_x``, ``origin_y``, ``theta`` columns)."""


@dataclass(frozen=True)
class TensorSpec:
    key: str
    per: str  # "agents" or "lanes": what the leading dimension counts
    shape: tuple[int, ...]  # after the leading dimension
    dtype: np.dtype


_F32, _U8, _BOOL = np.dtype("<f4"), np.dtype("u1"), np.dtype("?")
TENSOR_LAYOUT: tuple[TensorSpec, ...] = (
    TensorSpec("x", "agents", (AV2_HISTORY_NUM_TIMESTEPS, XY), _F32),
    TensorSpec("y", "agents", (AV2_FUTURE_NUM_TIMESTEPS, XY), _F32),
    TensorSpec("x_positions", "agents", (AV2_HISTORY_NUM_TIMESTEPS, XY), _F32),
    TensorSpec("x_centers", "agents", (XY,), _F32),
    TensorSpec("x_angles", "agents", (AV2_SCENARIO_NUM_TIMESTEPS,), _F32),
    TensorSpec("x_velocity", "agents", (AV2_SCENARIO_NUM_TIMESTEPS,), _F32),
    TensorSpec("x_velocity_diff", "agents", (AV2_HISTORY_NUM_TIMESTEPS,), _F32),
    TensorSpec("lane_positions", "lanes", (CENTERLINE_NUM_POINTS, XY), _F32),
    TensorSpec("lane_centers", "lanes", (XY,), _F32),
    TensorSpec("lane_angles", "lanes", (), _F32),
    TensorSpec("lane_attr", "lanes", (LANE_ATTR_CHANNELS,), _F32),
    TensorSpec("x_attr", "agents", (AGENT_ATTR_CHANNELS,), _U8),
    TensorSpec("x_padding_mask", "agents", (AV2_SCENARIO_NUM_TIMESTEPS,), _BOOL),
    TensorSpec("lane_padding_mask", "lanes", (CENTERLINE_NUM_POINTS,), _BOOL),
)
TENSOR_KEYS: tuple[str, ...] = tuple(spec.key for spec in TENSOR_LAYOUT)
AGENT_KEYS: tuple[str, ...] = tuple(spec.key for spec in TENSOR_LAYOUT if spec.per == "agents")
LANE_KEYS: tuple[str, ...] = tuple(spec.key for spec in TENSOR_LAYOUT if spec.per == "lanes")


class FeatureError(FmaeError):
    """A scenario cannot be featurised, or its cached features are missing or stale."""


@dataclass(frozen=True)
class FeatureFailure:
    """One scenario that could not be featurised; `error` says why and what to do."""

    scenario_id: str
    error: str

    def message(self) -> str:
        return f"scenario {self.scenario_id}: {self.error}"


def blob_size(num_agents: int, num_lanes: int) -> int:
    counts = {"agents": num_agents, "lanes": num_lanes}
    return sum(counts[s.per] * int(np.prod(s.shape, dtype=np.int64)) * s.dtype.itemsize for s in TENSOR_LAYOUT)


def encode_tensors(arrays: dict[str, np.ndarray]) -> bytes:
    """The cache blob of one scenario's arrays (numpy, in the dtypes of TENSOR_LAYOUT)."""
    return b"".join(np.ascontiguousarray(arrays[s.key], dtype=s.dtype).tobytes() for s in TENSOR_LAYOUT)


def decode_tensors(blob: memoryview | bytes | np.ndarray, num_agents: int, num_lanes: int,
                   scenario_id: str) -> dict[str, torch.Tensor]:
    """Tensors of a cache blob (copies, so callers may modify them)."""
    buffer = np.frombuffer(blob, dtype=np.uint8)
    expected = blob_size(num_agents, num_lanes)
    if buffer.size != expected:
        raise FeatureError(
            f"scenario {scenario_id}: cached features hold {buffer.size} bytes, expected {expected} for "
            f"{num_agents} agents and {num_lanes} lanes; rebuild them with `fmae features build --rebuild`"
        )
    counts = {"agents": num_agents, "lanes": num_lanes}
    out: dict[str, torch.Tensor] = {}
    offset = 0
    for spec in TENSOR_LAYOUT:
        shape = (counts[spec.per], *spec.shape)
        count = int(np.prod(shape, dtype=np.int64))
        array = np.frombuffer(buffer, dtype=spec.dtype, count=count, offset=offset).reshape(shape)
        out[spec.key] = torch.from_numpy(array.copy())
        offset += count * spec.dtype.itemsize
    return out


def make_sample(tensors: dict[str, torch.Tensor], *, scenario_id: str, city: str, track_ids: list[str],
                origin_xy: tuple[float, float], theta: float) -> dict[str, Any]:
    """The sample dict of the model contract from decoded or freshly computed tensors."""
    sample: dict[str, Any] = dict(tensors)
    sample["origin"] = torch.tensor(origin_xy, dtype=SCENE_DTYPE)
    sample["theta"] = torch.tensor(theta, dtype=SCENE_DTYPE)
    sample["scenario_id"] = scenario_id
    sample["track_ids"] = list(track_ids)
    sample["city"] = city
    return sample
