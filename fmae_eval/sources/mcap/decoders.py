"""Message decoders: what turns one message profile's messages into frames and lane maps.

The log reader (`logstream.py`) knows a profile only through `Decoder`: whether it reads a
channel's schema as objects or as a map, and how a message of that channel becomes a `FrameData` (the tracked objects of
one frame, as columns) or lane segments with AV2's fields (`LaneFields`). The fmae profile is
the first decoder; another profile (ROS 2 Autoware TrackedObjects and Lanelet2 maps) is one
more class with the same methods (fmae_eval/sources/ros2/decoders.py), with `bind` to build a channel's
decoder from the definition the log stores, and `ego` for an ego topic (EGO).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Protocol

import msgspec
import numpy as np

from fmae_eval.failures import one_line
from fmae_eval.ingest.lanes import LaneFields
from fmae_eval.ingest.tables import FLOAT_COLUMNS
from fmae_eval.sources.mcap import profile

OBJECTS, MAP, EGO = "objects", "map", "ego"  # what a channel holds
AV2_CATEGORY_MAX = 3  # object_category: 0 fragment, 1 unscored, 2 scored, 3 focal


class BadMessage(Exception):
    """A message that cannot be used: a one-line reason (the reader adds the log time and offset)."""


class StopLog(Exception):
    """A message that means the log cannot be used from here on (objects in a frame other than the
    map's): a one-line reason; the windows before it are kept."""


@dataclass(frozen=True)
class FrameData:
    """One frame's tracked objects as columns, one entry per object, in the frame's order."""

    track_id: list[str]
    object_type: list[str]
    object_category: np.ndarray | None  # (n,) int64, or None when the frame carries no categories
    values: np.ndarray  # (n, 5) float64: FLOAT_COLUMNS (map frame; metres, radians, metres per second)
    stamp_ns: int | None = None  # the frame's own time (a ROS header.stamp); None: the message's log time

    def __len__(self) -> int:
        return len(self.track_id)


class Decoder(Protocol):
    """One message profile."""

    name: str

    def reads(self, kind: str, schema_name: str, schema_encoding: str, message_encoding: str) -> bool:
        """Whether this decoder reads a channel with this schema and encoding as `kind` (OBJECTS or MAP)."""

    def frame(self, data: bytes) -> FrameData:
        """The tracked objects of one objects message; raises BadMessage."""

    def lane_map(self, data: bytes) -> list[LaneFields]:
        """The lane segments of one map message, in the message's order; raises BadMessage."""


class _LaneMapRows(msgspec.Struct):
    """profile.LaneMap on the wire, decoded straight into the lane fields ingest keeps."""

    lane_segments: list[LaneFields]


_MAP_ROWS = msgspec.json.Decoder(_LaneMapRows)


def _non_finite(data: bytes) -> str | None:
    """Which column holds a NaN or an infinity (JSON has neither, but Python's json writes them)."""
    try:
        raw = json.loads(data)
    except ValueError:
        return None
    if not isinstance(raw, dict):
        return None
    for name in FLOAT_COLUMNS:
        values = raw.get(name)
        if isinstance(values, list):
            for i, v in enumerate(values):
                if isinstance(v, float) and not math.isfinite(v):
                    tracks = raw.get("track_id")
                    track = tracks[i] if isinstance(tracks, list) and i < len(tracks) else f"#{i}"
                    return f"non-finite {name} ({v}) for track {track}"
    return None


class FmaeProfileDecoder:
    """The fmae profile (fmae_eval/sources/mcap/profile.py): JSON messages with the profile's JSON Schemas."""

    name = f"fmae profile {profile.PROFILE_VERSION}"

    def reads(self, kind: str, schema_name: str, schema_encoding: str, message_encoding: str) -> bool:
        """Whether a `kind` channel of this schema is the profile's: its JSON Schema for `kind`, JSON messages."""
        return (schema_name == (profile.OBJECTS_SCHEMA if kind == OBJECTS else profile.MAP_SCHEMA)
                and schema_encoding == profile.SCHEMA_ENCODING and message_encoding == profile.MESSAGE_ENCODING)

    def frame(self, data: bytes) -> FrameData:
        """One objects message as columns; raises BadMessage if malformed, non-finite or of an out-of-range category."""
        try:
            frame = profile.FRAME_DECODER.decode(data)
        except msgspec.MsgspecError as exc:
            raise BadMessage(_non_finite(data) or f"malformed {profile.OBJECTS_SCHEMA} message ({one_line(exc)})")
        wrong = frame.check()
        if wrong is not None:
            raise BadMessage(wrong)
        values = np.array([frame.position_x, frame.position_y, frame.heading, frame.velocity_x, frame.velocity_y],
                          dtype=np.float64).T.reshape(len(frame), len(FLOAT_COLUMNS))
        if not np.isfinite(values).all():
            row, column = np.argwhere(~np.isfinite(values))[0]
            raise BadMessage(f"non-finite {FLOAT_COLUMNS[column]} ({values[row, column]}) for track "
                             f"{frame.track_id[row]}")
        category = None
        if frame.object_category is not None:
            category = np.array(frame.object_category, dtype=np.int64)
            outside = (category < 0) | (category > AV2_CATEGORY_MAX)
            if outside.any():
                row = int(np.argmax(outside))
                raise BadMessage(f"object_category {category[row]} for track {frame.track_id[row]} is outside "
                                 f"0..{AV2_CATEGORY_MAX}")
        return FrameData(frame.track_id, frame.object_type, category, values)

    def lane_map(self, data: bytes) -> list[LaneFields]:
        """The lane segments of one map message; raises BadMessage if malformed."""
        try:
            return _MAP_ROWS.decode(data).lane_segments
        except msgspec.MsgspecError as exc:
            raise BadMessage(f"malformed {profile.MAP_SCHEMA} message ({one_line(exc)})")


DECODERS: tuple[Decoder, ...] = (FmaeProfileDecoder(),)


def _decoders() -> tuple[Decoder, ...]:
    from fmae_eval.sources.ros2.decoders import (
        AUTOWARE,  # imports nothing heavy until a channel is bound
    )

    return (*DECODERS, AUTOWARE)


def decoder_for(kind: str, schema_name: str, schema_encoding: str, message_encoding: str) -> Decoder | None:
    """The first decoder that reads a channel with this schema as `kind`, or None."""
    return next((d for d in _decoders() if d.reads(kind, schema_name, schema_encoding, message_encoding)), None)


def known_schemas(kind: str) -> str:
    """The schemas the decoders read as `kind`, for error messages."""
    from fmae_eval.sources.ros2.decoders import AUTOWARE

    if kind == EGO:
        return AUTOWARE.known(kind)
    name = profile.OBJECTS_SCHEMA if kind == OBJECTS else profile.MAP_SCHEMA
    fmae = f"{name} ({profile.SCHEMA_ENCODING} schema, {profile.MESSAGE_ENCODING} messages)"
    return f"{fmae} or {AUTOWARE.known(kind)}" if kind == OBJECTS else fmae
