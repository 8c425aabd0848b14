"""The Autoware decoder: ROS 2 CDR messages decoded from the definitions the bag stores.

Channels: TrackedObjects (autoware_perception_msgs, or the older autoware_auto_perception_msgs)
as OBJECTS, nav_msgs/Odometry as EGO; schema encodings `ros2msg` and `ros2idl`, message
encoding `cdr`. A channel without a stored definition (a Humble `.db3` bag) uses the shipped
ones (msgs.py). Decoding is rosbags' generated CDR code (see the README for the measured choice).

A tracked object becomes one row:
- track id: `object_id.uuid` (16 bytes) as a canonical UUID string (8-4-4-4-12 lowercase hex);
- object type: the label of the classification with the highest probability (the first of equal
  ones), through OBJECT_TYPES; an object without classifications is `unknown`;
- position and heading: the pose (`kinematics.pose_with_covariance.pose`), which must be in the
  map frame (`header.frame_id`; another frame stops the log, naming it); heading = the
  quaternion's yaw;
- velocity: `twist_with_covariance.twist.linear` is in the object's own frame (Autoware's
  convention), rotated into the map frame by the pose's yaw;
- orientation_availability: AVAILABLE as is; SIGN_UNKNOWN: the yaw turned by pi when the map
  frame velocity points backwards (dot product < 0); UNAVAILABLE: the heading is the direction of
  the map-frame velocity when the speed is at least HEADING_FROM_MOTION_MIN_SPEED_MPS, else the
  quaternion's yaw as published (the tracker's own guess).
- frame time: `header.stamp`, not the recorder's log time.
The ego (Odometry: pose in `header.frame_id`, twist in `child_frame_id`, as nav_msgs defines
them) becomes the track `AV` (vehicle) in every step it is seen at.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass

import numpy as np

from fmae_eval.ingest.tables import FLOAT_COLUMNS, one_line
from fmae_eval.mcap.decoders import EGO, OBJECTS, BadMessage, FrameData, StopLog
from fmae_eval.ros2 import msgs

SCHEMA_ENCODINGS = ("ros2msg", "ros2idl")
MESSAGE_ENCODING = "cdr"
DEFAULT_MAP_FRAME = "map"
HEADING_FROM_MOTION_MIN_SPEED_MPS = 0.5
UNAVAILABLE, SIGN_UNKNOWN, AVAILABLE = 0, 1, 2

# Autoware ObjectClassification label -> AV2 object type
OBJECT_TYPES = {
    0: "unknown",       # UNKNOWN
    1: "vehicle",       # CAR
    2: "vehicle",       # TRUCK
    3: "bus",           # BUS
    4: "vehicle",       # TRAILER
    5: "motorcyclist",  # MOTORCYCLE
    6: "cyclist",       # BICYCLE
    7: "pedestrian",    # PEDESTRIAN
}
# AV2 object type -> label, for writing bags (types that come back as themselves; the others are UNKNOWN)
LABELS = {"vehicle": 1, "bus": 3, "motorcyclist": 5, "cyclist": 6, "pedestrian": 7}
EGO_OBJECT_TYPE = "vehicle"


@dataclass(frozen=True)
class EgoState:
    stamp_ns: int
    values: np.ndarray  # (5,) FLOAT_COLUMNS


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def yaw_of(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def track_id_of(object_uuid) -> str:
    return str(uuid.UUID(bytes=bytes(object_uuid)))


def _types_from_schema(schema_name: str, encoding: str, text: str) -> dict:
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    if encoding == "ros2msg":
        return get_types_from_msg(text, schema_name)
    types: dict = {}
    sections = text.split(msgs.IDL_SEPARATOR)[1:] if text.startswith(msgs.IDL_SEPARATOR) else [text]
    for section in sections:
        body = section.split("\n", 1)[1] if section.startswith("IDL: ") else section
        # rosbags' IDL grammar has no preprocessor: the #include lines only name the other sections
        types.update(get_types_from_idl("\n".join(line for line in body.splitlines() if not line.startswith("#"))))
    return types


class _Channel:
    """One channel's typestore and what its messages become."""

    def __init__(self, kind: str, typename: str, store, map_frame: str) -> None:
        self.kind = kind
        self.typename = typename
        self.store = store
        self.map_frame = map_frame
        self.name = f"ROS 2 {typename}"

    def _decode(self, data: bytes):
        try:
            return self.store.deserialize_cdr(data, self.typename)
        except Exception as exc:
            raise BadMessage(f"malformed {self.typename} message ({one_line(exc)})")

    def _check_frame(self, frame_id: str) -> None:
        if frame_id != self.map_frame:
            raise StopLog(f"{self.typename} in frame '{frame_id}', not the map frame '{self.map_frame}': fmae takes "
                          f"positions in the map frame (transform them, or pass --map-frame {frame_id} if that is the "
                          "map's frame)")

    def frame(self, data: bytes) -> FrameData:
        message = self._decode(data)
        self._check_frame(message.header.frame_id)
        objects = message.objects
        n = len(objects)
        values = np.empty((n, len(FLOAT_COLUMNS)), dtype=np.float64)
        track_ids, types = [], []
        for i, obj in enumerate(objects):
            track_ids.append(track_id_of(obj.object_id.uuid))
            best, label = -1.0, 0
            for c in obj.classification:
                if c.probability > best:
                    best, label = c.probability, c.label
            types.append(OBJECT_TYPES.get(int(label), "unknown"))
            kin = obj.kinematics
            pose = kin.pose_with_covariance.pose
            linear = kin.twist_with_covariance.twist.linear
            yaw = yaw_of(pose.orientation)
            cos, sin = math.cos(yaw), math.sin(yaw)
            vx, vy = cos * linear.x - sin * linear.y, sin * linear.x + cos * linear.y
            availability = kin.orientation_availability
            if availability == SIGN_UNKNOWN and vx * cos + vy * sin < 0.0:
                yaw = math.atan2(-sin, -cos)
            elif availability == UNAVAILABLE and math.hypot(vx, vy) >= HEADING_FROM_MOTION_MIN_SPEED_MPS:
                yaw = math.atan2(vy, vx)
            values[i] = (pose.position.x, pose.position.y, yaw, vx, vy)
        if not np.isfinite(values).all():
            row, column = np.argwhere(~np.isfinite(values))[0]
            raise BadMessage(f"non-finite {FLOAT_COLUMNS[column]} ({values[row, column]}) for track {track_ids[row]}")
        if len(set(track_ids)) != n:
            repeated = next(t for t in track_ids if track_ids.count(t) > 1)
            raise BadMessage(f"track {repeated} appears twice in the frame")
        return FrameData(track_ids, types, None, values, stamp_ns(message.header.stamp))

    def ego(self, data: bytes) -> EgoState:
        message = self._decode(data)
        self._check_frame(message.header.frame_id)
        pose, linear = message.pose.pose, message.twist.twist.linear
        yaw = yaw_of(pose.orientation)
        cos, sin = math.cos(yaw), math.sin(yaw)
        values = np.array([pose.position.x, pose.position.y, yaw, cos * linear.x - sin * linear.y,
                           sin * linear.x + cos * linear.y])
        if not np.isfinite(values).all():
            column = int(np.argmax(~np.isfinite(values)))
            raise BadMessage(f"non-finite ego {FLOAT_COLUMNS[column]} ({values[column]})")
        return EgoState(stamp_ns(message.header.stamp), values)

    def lane_map(self, data: bytes):  # pragma: no cover - Autoware bags carry no lane map fmae reads
        raise BadMessage("ROS 2 messages carry no lane map fmae reads: give a Lanelet2 map (--map)")

    def message(self, data: bytes):
        """The decoded message itself (PredictedObjects)."""
        return self._decode(data)


class AutowareDecoder:
    """Reads the Autoware topics; `bind` gives the decoder of one channel, from its stored definition."""

    name = "ROS 2 (Autoware)"
    types = {OBJECTS: msgs.OBJECTS_TYPES, EGO: msgs.EGO_TYPES, "predicted": msgs.PREDICTED_TYPES}

    def reads(self, kind: str, schema_name: str, schema_encoding: str, message_encoding: str) -> bool:
        return (schema_name in self.types.get(kind, ()) and message_encoding == MESSAGE_ENCODING
                and schema_encoding in (*SCHEMA_ENCODINGS, ""))

    def bind(self, kind: str, schema_name: str, schema_encoding: str, schema_data: bytes,
             map_frame: str = DEFAULT_MAP_FRAME) -> _Channel:
        """The channel's decoder; raises BadMessage when its definition cannot be used."""
        from rosbags.typesys import Stores, get_typestore

        if not schema_data:
            store = msgs.typestore()
            if schema_name not in store.fielddefs:
                raise BadMessage(f"the bag stores no definition of {schema_name} and fmae ships none (it ships "
                                 f"{', '.join((*msgs.OBJECTS_TYPES[:1], *msgs.PREDICTED_TYPES[:1], msgs.ODOMETRY))})")
            return _Channel(kind, schema_name, store, map_frame)
        try:
            types = _types_from_schema(schema_name, schema_encoding, schema_data.decode())
            store = get_typestore(Stores.EMPTY)
            store.register(types)
            store.get_msgdef(schema_name)  # compiles the type now: a bad definition fails here, once
        except Exception as exc:
            raise BadMessage(f"the stored {schema_encoding} definition of {schema_name} cannot be used "
                             f"({one_line(exc)})")
        return _Channel(kind, schema_name, store, map_frame)

    def known(self, kind: str) -> str:
        return f"{' or '.join(self.types.get(kind, ()))} (ros2msg or ros2idl schema, cdr messages)"


AUTOWARE = AutowareDecoder()
