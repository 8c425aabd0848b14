"""One featurised scenario: its tensors, how they are packed into a cache blob, and its errors.

The sample's keys, shapes and dtypes are the models' contract, defined once in
``fmae_eval.models.batch`` (``AGENT_FIELDS``, ``LANE_FIELDS``, ``SCENE_FIELDS``): per-agent
keys with N agents, the focal track first; per-lane keys with M lanes; ``origin``/``theta``
scene tensors; plus ``scenario_id``, ``city`` and ``track_ids`` (agent order).

In the cache all tensors of a scenario are one BLOB: the raw little-endian bytes of each
array of `TENSOR_LAYOUT`, one after the other. Shapes follow from (N, M), which are stored
beside it; the float32 arrays come first so every array starts 4-byte aligned. The cache
keeps ``origin`` and ``theta`` in float64 columns (``origin_x``, ``origin_y``, ``theta``).
Any change of the layout (a key, a shape, a dtype, their order) needs a new FEATURE_VERSION.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, AV2_HISTORY_NUM_TIMESTEPS
from fmae_eval.errors import FmaeError
from fmae_eval.models.batch import AGENT_FIELDS, LANE_FIELDS, SCENE_FIELDS, agent_fields

AV2_LAYOUT = (AV2_HISTORY_NUM_TIMESTEPS, AV2_FUTURE_NUM_TIMESTEPS)  # (history, future) steps of an AV2 sample


@dataclass(frozen=True)
class TensorSpec:
    """One stored tensor: key, what its leading dimension counts ("agents" or "lanes"), the rest of its shape, dtype."""
    key: str
    per: str  # "agents" or "lanes": what the leading dimension counts
    shape: tuple[int, ...]  # after the leading dimension
    dtype: np.dtype


_NUMPY_DTYPES: dict[torch.dtype, np.dtype] = {
    torch.float32: np.dtype("<f4"),
    torch.uint8: np.dtype("u1"),
    torch.bool: np.dtype("?"),
}


@functools.cache
def tensor_layout(steps: tuple[int, int] = AV2_LAYOUT) -> tuple[TensorSpec, ...]:
    """The sample's tensors (``fmae_eval.models.batch``) for `steps` (history, future; a task's
    ``history_steps``, ``future_steps``), wider dtypes first, else in the contract's order."""
    specs = [
        TensorSpec(key, per, shape, _NUMPY_DTYPES[dtype])
        for fields, per in ((agent_fields(*steps), "agents"), (LANE_FIELDS, "lanes"))
        for key, (shape, dtype) in fields.items()
    ]
    return tuple(sorted(specs, key=lambda spec: -spec.dtype.itemsize))  # stable: ties keep their order


TENSOR_LAYOUT: tuple[TensorSpec, ...] = tensor_layout()
TENSOR_KEYS: tuple[str, ...] = tuple(spec.key for spec in TENSOR_LAYOUT)
AGENT_KEYS: tuple[str, ...] = tuple(AGENT_FIELDS)
LANE_KEYS: tuple[str, ...] = tuple(LANE_FIELDS)


class FeatureError(FmaeError):
    """A scenario cannot be featurised, or its cached features are missing or stale."""


@dataclass(frozen=True)
class FeatureFailure:
    """One scenario that could not be featurised; `error` says why and what to do."""

    scenario_id: str
    error: str

    def message(self) -> str:
        """The failure in one line: `scenario <id>: <error>`."""
        return f"scenario {self.scenario_id}: {self.error}"


def blob_size(num_agents: int, num_lanes: int, steps: tuple[int, int] = AV2_LAYOUT) -> int:
    """Bytes of the encoded tensors of a scenario with `num_agents` agents and `num_lanes` lanes (of `steps`)."""
    counts = {"agents": num_agents, "lanes": num_lanes}
    return sum(counts[s.per] * math.prod(s.shape) * s.dtype.itemsize for s in tensor_layout(steps))


def encode_tensors(arrays: dict[str, np.ndarray]) -> bytes:
    """The cache blob of one scenario's arrays (numpy, in the dtypes of TENSOR_LAYOUT)."""
    return b"".join(np.ascontiguousarray(arrays[s.key], dtype=s.dtype).tobytes() for s in TENSOR_LAYOUT)


def decode_tensors(blob: memoryview | bytes | np.ndarray, num_agents: int, num_lanes: int,
                   scenario_id: str, steps: tuple[int, int] = AV2_LAYOUT) -> dict[str, torch.Tensor]:
    """Tensors of a cache blob of a task of `steps` (history, future) (copies, so callers may modify them)."""
    arrays = decode_arrays(blob, num_agents, num_lanes, scenario_id, steps)
    return {key: torch.from_numpy(array) for key, array in arrays.items()}


def decode_arrays(blob: memoryview | bytes | np.ndarray, num_agents: int, num_lanes: int,
                  scenario_id: str, steps: tuple[int, int] = AV2_LAYOUT) -> dict[str, np.ndarray]:
    """The numpy arrays of a cache blob of a task of `steps` (history, future), keyed as TENSOR_LAYOUT, in
    their stored dtypes (copies, writable); FeatureError when the blob's size does not fit the counts."""
    buffer = np.frombuffer(blob, dtype=np.uint8)
    expected = blob_size(num_agents, num_lanes, steps)
    if buffer.size != expected:
        raise FeatureError(
            f"scenario {scenario_id}: cached features hold {buffer.size} bytes, expected {expected} for "
            f"{num_agents} agents and {num_lanes} lanes; rebuild them with `fmae features build --rebuild`"
        )
    counts = {"agents": num_agents, "lanes": num_lanes}
    out: dict[str, np.ndarray] = {}
    offset = 0
    for spec in tensor_layout(steps):
        shape = (counts[spec.per], *spec.shape)
        count = math.prod(shape)
        array = np.frombuffer(buffer, dtype=spec.dtype, count=count, offset=offset).reshape(shape)
        out[spec.key] = array.copy()
        offset += count * spec.dtype.itemsize
    return out


def make_sample(tensors: dict[str, torch.Tensor], *, scenario_id: str, city: str, track_ids: list[str],
                origin_xy: tuple[float, float], theta: float) -> dict[str, Any]:
    """The sample dict of the model contract from decoded or freshly computed tensors."""
    sample: dict[str, Any] = dict(tensors)
    sample["origin"] = torch.tensor(origin_xy, dtype=SCENE_FIELDS["origin"][1])
    sample["theta"] = torch.tensor(theta, dtype=SCENE_FIELDS["theta"][1])
    sample["scenario_id"] = scenario_id
    sample["track_ids"] = list(track_ids)
    sample["city"] = city
    return sample
