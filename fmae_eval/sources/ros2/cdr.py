"""Direct columnar CDR decoding of the two messages an Autoware ingest reads by the thousand.

rosbags' generated code builds a Python object per field (about 1.3 ms for a TrackedObjects
message of 50 objects); an ingest needs only a few columns of it. This module reads those
columns straight from the little-endian CDR buffer (`RawObjects`, `RawOdometry`) for the layouts
it was written for, and nothing else:

- `autoware_perception_msgs/msg/TrackedObjects` (PERCEPTION_TRACKED_OBJECTS below) and the older
  `autoware_auto_perception_msgs/msg/TrackedObjects` (AUTO_TRACKED_OBJECTS: orientation_availability
  before the twist, `shape` a sequence);
- `nav_msgs/msg/Odometry` (ODOMETRY).

A channel uses it only when the field list of the definition the bag stores (parsed by rosbags,
`layout`) is exactly one of these; any other definition (an extra field, another order, another
type) decodes with rosbags. A message the fast reader cannot take (big-endian encapsulation, a
count or string running past the end, a size rosbags would reject) raises NotFast and the caller
decodes it with rosbags, which gives the error where there is one.

CDR rules used (as rosbags and Fast-CDR apply them): positions count from the end of the 4-byte
encapsulation header; each primitive is aligned to its size (strings and sequence counts to 4);
a struct has no alignment of its own beyond its first primitive; a fixed array has no count; a
string is a uint32 length (terminator included) and the bytes. A message may end with up to 3
bytes of padding.

The objects of a message are located either with one stride (the common case: every object has
the same number of classifications and footprint points, and the stride keeps the 8-byte phase;
checked for every object before it is used) or by a walk over the objects that reads only the
counts; the columns are then gathered with numpy.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from fmae_eval.sources.ros2 import msgs


class NotFast(Exception):
    """The fast reader does not take this message: decode it with rosbags."""


# -- layouts -------------------------------------------------------------------------------------

def layout(store, typename: str) -> tuple[str, ...]:
    """The message's leaves as `path type` lines, depth first, from a rosbags typestore's field
    definitions: `name[]` a sequence (bounds dropped: CDR writes bounded and unbounded ones alike),
    `type[N]` a fixed array, strings as `string`. Constants are not part of a layout."""
    out: list[str] = []

    def walk(name: str, prefix: str) -> None:
        for field, (kind, detail) in store.fielddefs[name][1]:
            path = f"{prefix}{field}"
            kind = int(kind)
            if kind == 1:  # base type
                out.append(f"{path} {detail[0]}")
            elif kind == 2:  # a message type
                walk(detail, path + ".")
            else:
                sub, size = detail
                suffix = f"[{size}]" if kind == 3 else "[]"
                if int(sub[0]) == 1:
                    out.append(f"{path} {sub[1][0]}{suffix}")
                else:
                    out.append(f"{path}{suffix}")
                    walk(sub[1], f"{path}{suffix}.")

    walk(typename, "")
    return tuple(out)


def _lines(text: str) -> tuple[str, ...]:
    return tuple(line.strip() for line in text.splitlines() if line.strip())


_HEADER = """
header.stamp.sec int32
header.stamp.nanosec uint32
header.frame_id string
"""
_POSE = """
{p}.pose.position.x float64
{p}.pose.position.y float64
{p}.pose.position.z float64
{p}.pose.orientation.x float64
{p}.pose.orientation.y float64
{p}.pose.orientation.z float64
{p}.pose.orientation.w float64
{p}.covariance float64[36]
"""
_TWIST = """
{p}.{t}.linear.x float64
{p}.{t}.linear.y float64
{p}.{t}.linear.z float64
{p}.{t}.angular.x float64
{p}.{t}.angular.y float64
{p}.{t}.angular.z float64
{p}.covariance float64[36]
"""
_OBJECT_HEAD = """
objects[]
objects[].object_id.uuid uint8[16]
objects[].existence_probability float32
objects[].classification[]
objects[].classification[].label uint8
objects[].classification[].probability float32
"""
_FOOTPRINT = """
{s}.type uint8
{s}.footprint.points[]
{s}.footprint.points[].x float32
{s}.footprint.points[].y float32
{s}.footprint.points[].z float32
{s}.dimensions.x float64
{s}.dimensions.y float64
{s}.dimensions.z float64
"""
_K = "objects[].kinematics"
_POSE_K = _POSE.format(p=f"{_K}.pose_with_covariance")
_TWIST_K = _TWIST.format(p=f"{_K}.twist_with_covariance", t="twist")
_ACCEL_K = _TWIST.format(p=f"{_K}.acceleration_with_covariance", t="accel")

PERCEPTION_TRACKED_OBJECTS = _lines(
    _HEADER + _OBJECT_HEAD + _POSE_K + _TWIST_K + _ACCEL_K
    + f"{_K}.orientation_availability uint8\n{_K}.is_stationary bool\n" + _FOOTPRINT.format(s="objects[].shape"))
AUTO_TRACKED_OBJECTS = _lines(
    _HEADER + _OBJECT_HEAD + _POSE_K + f"{_K}.orientation_availability uint8\n" + _TWIST_K + _ACCEL_K
    + f"{_K}.is_stationary bool\nobjects[].shape[]\n" + _FOOTPRINT.format(s="objects[].shape[]"))
ODOMETRY = _lines(_HEADER + "child_frame_id string\n" + _POSE.format(p="pose") + _TWIST.format(p="twist", t="twist"))

LAYOUTS = {PERCEPTION_TRACKED_OBJECTS: "perception", AUTO_TRACKED_OBJECTS: "auto", ODOMETRY: "odometry"}
FAST_TYPES = {"perception": msgs.TRACKED_OBJECTS, "auto": msgs.AUTO_TRACKED_OBJECTS, "odometry": msgs.ODOMETRY}


def fast_layout(store, typename: str) -> str | None:
    """Which fast reader takes messages of `typename` as `store` defines them ('perception', 'auto',
    'odometry'), or None: the field list must be exactly the one the reader was written for."""
    try:
        return LAYOUTS.get(layout(store, typename))
    except (KeyError, TypeError, ValueError):
        return None


# -- columns ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RawObjects:
    """The columns of a TrackedObjects message that ingest uses, as the message has them."""

    stamp_ns: int
    frame_id: str
    uuids: list[bytes]           # (n) object_id.uuid, 16 bytes each
    class_counts: np.ndarray     # (n,) int64: classifications per object
    class_labels: np.ndarray     # (sum of counts,) uint8, the objects' classifications in order
    class_probs: np.ndarray      # (sum of counts,) float32
    pose: np.ndarray             # (n, 7) float64: position x y z, orientation x y z w
    linear: np.ndarray           # (n, 2) float64: twist.linear x, y (the object's frame)
    availability: np.ndarray     # (n,) uint8: orientation_availability


@dataclass(frozen=True)
class RawOdometry:
    """The fields of an Odometry message that ingest uses: stamp, frame, pose (x y z, qx qy qz qw), linear velocity."""
    stamp_ns: int
    frame_id: str
    pose: tuple[float, ...]      # position x y z, orientation x y z w
    linear: tuple[float, float]  # twist.twist.linear x, y (child_frame_id)


_HEAD = struct.Struct("<iII")          # stamp.sec, stamp.nanosec, frame_id length
_U32 = struct.Struct("<I").unpack_from
_POSE7 = struct.Struct("<7d").unpack_from
_TWO = struct.Struct("<2d").unpack_from
_ENCAPSULATION_LE = b"\x00\x01"
_POSE_WITH_COVARIANCE = 8 * (7 + 36)
_TWIST_WITH_COVARIANCE = 8 * (6 + 36)
_F8 = np.dtype("<f8")
_F4 = np.dtype("<f4")


def _string(data, pos: int) -> tuple[str, int]:
    """A CDR string at (4-aligned) body position `pos`; (text, position after it)."""
    if pos + 8 > len(data):
        raise NotFast
    length = _U32(data, 4 + pos)[0]
    end = pos + 4 + length
    if length < 1 or end + 4 > len(data) or data[3 + end] != 0:
        raise NotFast
    try:
        return bytes(data[8 + pos:3 + end]).decode(), end
    except UnicodeDecodeError:
        raise NotFast


def _header(data) -> tuple[int, str, int]:
    """(stamp ns, frame_id, body position after the header)."""
    if len(data) < 16 or bytes(data[:2]) != _ENCAPSULATION_LE:
        raise NotFast
    sec, nanosec, _ = _HEAD.unpack_from(data, 4)
    frame_id, pos = _string(data, 8)
    return sec * 1_000_000_000 + nanosec, frame_id, pos


def _check_end(data, end: int) -> None:
    """The message ends at body position `end`: as rosbags, at most 3 bytes of padding after it."""
    if not len(data) - 7 <= end + 4 <= len(data):
        raise NotFast


def odometry(data) -> RawOdometry:
    """nav_msgs/Odometry (layout ODOMETRY)."""
    stamp, frame_id, pos = _header(data)
    _, pos = _string(data, (pos + 3) & -4)  # child_frame_id
    pose = (pos + 7) & -8
    twist = pose + _POSE_WITH_COVARIANCE
    end = twist + _TWIST_WITH_COVARIANCE
    _check_end(data, end)
    return RawOdometry(stamp, frame_id, _POSE7(data, 4 + pose), _TWO(data, 4 + twist))


def _object(data, pos: int, auto: bool, limit: int) -> tuple[int, int, int, int, int, int, int]:
    """Walk one TrackedObject from body position `pos` (its uuid): (classification start, count,
    pose start, twist start, orientation_availability position, footprint points of the one
    shape (-1 when not exactly one), position after the object)."""
    pos = ((pos + 16 + 3) & -4) + 4  # uuid, existence_probability
    pos = (pos + 3) & -4
    if pos + 4 > limit:
        raise NotFast
    n_class = _U32(data, 4 + pos)[0]
    classes = pos + 4
    pos = classes + 8 * n_class  # label uint8, 3 bytes padding, probability float32
    pose = (pos + 7) & -8
    if auto:
        availability = pose + _POSE_WITH_COVARIANCE
        twist = (availability + 1 + 7) & -8
        pos = twist + 2 * _TWIST_WITH_COVARIANCE + 1  # twist, acceleration, is_stationary
        pos = (pos + 3) & -4
        if pos + 4 > limit:
            raise NotFast
        shapes = _U32(data, 4 + pos)[0]
        pos += 4
    else:
        twist = pose + _POSE_WITH_COVARIANCE
        availability = twist + 2 * _TWIST_WITH_COVARIANCE
        pos = availability + 2  # orientation_availability, is_stationary
        shapes = 1
    points = -1
    for _ in range(shapes):
        pos = (pos + 1 + 3) & -4  # type
        if pos + 4 > limit:
            raise NotFast
        n_points = _U32(data, 4 + pos)[0]
        pos = ((pos + 4 + 12 * n_points + 7) & -8) + 24  # points (x y z float32), dimensions
        if pos > limit:
            raise NotFast
        points = n_points if shapes == 1 else -1
    return classes, n_class, pose, twist, availability, points, pos


@lru_cache(maxsize=4096)  # the tracks alive lately (a drive sees ~10k an hour): memory stays flat
def uuid_string(raw: bytes) -> str:
    """16 bytes as a canonical UUID string (8-4-4-4-12 lowercase hex), as str(uuid.UUID(bytes=raw))."""
    h = raw.hex()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


def tracked_objects(data, auto: bool) -> RawObjects:
    """TrackedObjects (layout PERCEPTION_TRACKED_OBJECTS, or AUTO_TRACKED_OBJECTS when `auto`)."""
    stamp, frame_id, pos = _header(data)
    pos = (pos + 3) & -4
    limit = len(data) - 4
    if pos + 4 > limit:
        raise NotFast
    n = _U32(data, 4 + pos)[0]
    pos += 4
    if n * 1000 > limit:  # an object takes at least 1000 bytes
        raise NotFast
    body = np.frombuffer(data, dtype=np.uint8, offset=4)
    if n == 0:
        _check_end(data, pos)
        empty = np.zeros(0, dtype=np.float64)
        return RawObjects(stamp, frame_id, [], np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8),
                          np.zeros(0, dtype=np.float32), empty.reshape(0, 7), empty.reshape(0, 2),
                          np.zeros(0, dtype=np.uint8))
    rows: list[tuple[int, ...]] = []  # per object: start, then _object's values
    tail, tried = None, False
    for i in range(n):
        row = _object(data, pos, auto, limit)
        rows.append((pos, *row))
        # the first object whose size keeps the 8-byte phase is tried as the stride of the rest
        # (the first object of a message often starts at another phase than the others); once
        if not tried and (row[-1] - pos) % 8 == 0 and row[5] >= 0 and i < n - 1:
            tried = True
            tail = _stride(data, body, rows[-1], n - i, auto)
            if tail is not None:
                break
        pos = row[-1]
    if tail is None:
        _check_end(data, pos)
        table = np.array(rows, dtype=np.int64)
    else:
        table = np.concatenate([np.array(rows[:-1], dtype=np.int64).reshape(-1, 8), tail])
    starts, counts = table[:, 0], table[:, 2]
    if (counts == counts[0]).all():
        at = (table[:, 1, None] + 8 * np.arange(counts[0])).reshape(-1)
    else:
        owner_start = np.repeat(table[:, 1], counts)
        at = owner_start + 8 * (np.arange(len(owner_start)) - np.repeat(np.cumsum(counts) - counts, counts))
    labels = body[at]
    probs = body[at[:, None] + np.arange(4, 8)].view(_F4).reshape(-1)
    poses = body[table[:, 3, None] + np.arange(56)].view(_F8)
    linear = body[table[:, 4, None] + np.arange(16)].view(_F8)
    uuids = [bytes(data[4 + p:20 + p]) for p in starts.tolist()]
    return RawObjects(stamp, frame_id, uuids, counts, labels, probs, poses, linear, body[table[:, 5]])


def _stride(data, body: np.ndarray, row: tuple[int, ...], m: int, auto: bool) -> np.ndarray | None:
    """The rows of the `m` objects from the one at `row` on, when they all have its size (a multiple of
    8, so each starts at the same 8-byte phase) and its counts, and the message ends after them; else None."""
    start, classes, n_class, _, twist, availability, points, end = row
    stride = end - start
    last = start + m * stride
    if last + 4 > len(data) or len(data) - 7 > last + 4:
        return None
    shift = np.arange(m, dtype=np.int64) * stride
    if not (_u32s(body, classes - 4 + shift) == n_class).all():
        return None
    footprint = _footprint_count_at(twist, availability, auto)
    if not (_u32s(body, footprint + shift) == points).all():
        return None
    if auto and not (_u32s(body, footprint - 8 + shift) == 1).all():
        return None
    table = np.array(row, dtype=np.int64) + shift[:, None]
    table[:, 2], table[:, 6] = n_class, points
    return table


def _u32s(body: np.ndarray, at: np.ndarray) -> np.ndarray:
    return body[at[:, None] + np.arange(4)].view("<u4")[:, 0]


def _footprint_count_at(twist: int, availability: int, auto: bool) -> int:
    """Body position of the first object's footprint point count (the object's shape: one)."""
    if auto:
        pos = (twist + 2 * _TWIST_WITH_COVARIANCE + 1 + 3) & -4  # is_stationary, then the shape count
        return (pos + 4 + 1 + 3) & -4
    return (availability + 2 + 1 + 3) & -4
