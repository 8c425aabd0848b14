"""Writing Autoware-style bags and Lanelet2 maps (what the tests and the benchmark feed fmae).

`BagWriter` writes a `.mcap` file (schemas `ros2msg` or `ros2idl`, CDR messages, as rosbag2's
MCAP storage does) or a Humble-style `.db3` file (topics and messages tables, no definitions);
`tracked_objects` / `odometry` / `predicted_objects` build messages with rosbags' classes;
`write_lanelet2` writes AV2-style lane segments as a Lanelet2 OSM file.
"""

from __future__ import annotations

import math
import sqlite3
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from fmae_eval.ingest.lanelet2 import SUBTYPE_OF_LANE_TYPE, mark_tags
from fmae_eval.sources.ros2 import msgs
from fmae_eval.sources.ros2.decoders import LABELS, _types_from_schema

TRACK_NAMESPACE = uuid.UUID("0b5e2d7c-2a43-5f0e-8d43-6661652d726f")


def track_uuid(track_id: str) -> uuid.UUID:
    """The UUID a bag written from AV2 tracks gives track `track_id` (uuid5; fmae reads it back as str())."""
    return uuid.uuid5(TRACK_NAMESPACE, track_id)


class BagWriter:
    """One bag file: `.mcap` or `.db3` (by suffix); `definitions=False` leaves a .db3 without them (Humble)."""

    def __init__(self, path: Path, definitions: bool = True, chunk_size: int = 1 << 20) -> None:
        self.path = Path(path)
        self.db3 = self.path.suffix == ".db3"
        self.topics: dict[str, int] = {}
        if self.db3:
            self.path.unlink(missing_ok=True)
            self.con = sqlite3.connect(self.path)
            self.con.executescript("""
                create table schema(schema_version integer primary key, ros_distro text not null);
                create table metadata(id integer primary key, metadata_version integer not null, metadata text not null);
                create table topics(id integer primary key, name text not null, type text not null,
                    serialization_format text not null, offered_qos_profiles text not null);
                create table messages(id integer primary key, topic_id integer not null, timestamp integer not null,
                    data blob not null);
                create index timestamp_idx on messages (timestamp asc);
            """)
            if definitions:
                self.con.execute("create table message_definitions(id integer primary key, topic_type text not null, "
                                 "encoding text not null, encoded_message_definition text not null, "
                                 "type_description_hash text not null)")
            self.definitions = definitions
        else:
            self.stream = open(self.path, "wb")
            self.writer = Writer(self.stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self.writer.start(profile="ros2", library="fmae")
            self.channels: dict[str, int] = {}

    def add(self, topic: str, typename: str, schema_encoding: str = "ros2msg", schema: str | None = None) -> None:
        """Registers `topic` of message type `typename` (its schema from msgs unless given)."""
        text = schema if schema is not None else msgs.msg_schema(typename)
        if self.db3:
            topic_id = len(self.topics) + 1
            self.con.execute("insert into topics values (?, ?, ?, 'cdr', '')", [topic_id, topic, typename])
            if self.definitions:
                self.con.execute("insert into message_definitions (topic_type, encoding, encoded_message_definition, "
                                 "type_description_hash) values (?, ?, ?, '')", [typename, schema_encoding, text])
            self.topics[topic] = topic_id
        else:
            schema_id = self.writer.register_schema(typename, schema_encoding, text.encode())
            self.topics[topic] = self.writer.register_channel(topic, "cdr", schema_id)

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Writes one serialised message on `topic` at `log_time_ns`."""
        if self.db3:
            self.con.execute("insert into messages (topic_id, timestamp, data) values (?, ?, ?)",
                             [self.topics[topic], log_time_ns, bytes(data)])
        else:
            self.writer.add_message(self.topics[topic], log_time=log_time_ns, data=bytes(data),
                                    publish_time=log_time_ns)

    def close(self) -> None:
        """Commits and closes the .db3, or finishes the MCAP file."""
        if self.db3:
            self.con.commit()
            self.con.close()
        else:
            self.writer.finish()
            self.stream.close()


def write_metadata(folder: Path, files: list[str], storage: str = "mcap") -> None:
    """A rosbag2 folder's metadata.yaml naming `files` in order."""
    lines = ["rosbag2_bagfile_information:", "  version: 5", f"  storage_identifier: {storage}",
             "  relative_file_paths:", *[f"    - {f}" for f in files], "  topics_with_message_count: []", ""]
    (folder / "metadata.yaml").write_text("\n".join(lines))


def _time(types, ns: int):
    return types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(types, ns: int, frame_id: str):
    return types["std_msgs/msg/Header"](stamp=_time(types, ns), frame_id=frame_id)


def _pose(types, x: float, y: float, yaw: float):
    g = "geometry_msgs/msg/"
    return types[g + "Pose"](position=types[g + "Point"](x=x, y=y, z=0.0),
                             orientation=types[g + "Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


_COV = np.zeros(36)


def _kinematic_parts(types, x, y, yaw, vx, vy):
    """pose, twist (velocity in the object's frame) and zero acceleration, with covariances."""
    g = "geometry_msgs/msg/"
    cos, sin = math.cos(yaw), math.sin(yaw)
    tx, ty = cos * vx + sin * vy, -sin * vx + cos * vy
    zero = types[g + "Vector3"](x=0.0, y=0.0, z=0.0)
    pose = types[g + "PoseWithCovariance"](pose=_pose(types, x, y, yaw), covariance=_COV)
    twist = types[g + "TwistWithCovariance"](
        twist=types[g + "Twist"](linear=types[g + "Vector3"](x=tx, y=ty, z=0.0), angular=zero), covariance=_COV)
    accel = types[g + "AccelWithCovariance"](accel=types[g + "Accel"](linear=zero, angular=zero), covariance=_COV)
    return pose, twist, accel


def _shape(types, package: str):
    g = "geometry_msgs/msg/"
    return types[f"{package}/Shape"](type=0, footprint=types[g + "Polygon"](points=[]),
                                     dimensions=types[g + "Vector3"](x=4.5, y=1.8, z=1.5))


def tracked_objects(store, stamp_ns: int, objects: list[tuple], frame_id: str = "map",
                    package: str = msgs.PERCEPTION, availability: int = 2):
    """A TrackedObjects message: `objects` as (track uuid, AV2 object type, x, y, heading, vx, vy) in the map frame."""
    t = store.types
    items = []
    for object_uuid, object_type, x, y, yaw, vx, vy in objects:
        pose, twist, accel = _kinematic_parts(t, x, y, yaw, vx, vy)
        kinematics = t[f"{package}/TrackedObjectKinematics"](
            pose_with_covariance=pose, twist_with_covariance=twist, acceleration_with_covariance=accel,
            orientation_availability=availability, is_stationary=False)
        classes = [t[f"{package}/ObjectClassification"](label=LABELS.get(object_type, 0), probability=0.9),
                   t[f"{package}/ObjectClassification"](label=0, probability=0.1)]
        shape = _shape(t, package)
        items.append(t[f"{package}/TrackedObject"](
            object_id=t["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(object_uuid.bytes, dtype=np.uint8)),
            existence_probability=1.0, classification=classes, kinematics=kinematics,
            shape=[shape] if package == msgs.AUTO_PERCEPTION else shape))
    message = t[f"{package}/TrackedObjects"](header=_header(t, stamp_ns, frame_id), objects=items)
    return store.serialize_cdr(message, f"{package}/TrackedObjects")


def odometry(store, stamp_ns: int, x: float, y: float, yaw: float, vx: float, vy: float, frame_id: str = "map"):
    """A CDR-serialised nav_msgs Odometry at pose (x, y, yaw) with velocity (vx, vy), in `frame_id`."""
    t = store.types
    pose, twist, _ = _kinematic_parts(t, x, y, yaw, vx, vy)
    message = t[msgs.ODOMETRY](header=_header(t, stamp_ns, frame_id), child_frame_id="base_link", pose=pose,
                               twist=twist)
    return store.serialize_cdr(message, msgs.ODOMETRY)


def predicted_objects(store, stamp_ns: int, objects: list[tuple], frame_id: str = "map"):
    """PredictedObjects: `objects` as (uuid, [(confidence, time_step_s, [(x, y), ...]), ...])."""
    t = store.types
    p = msgs.PERCEPTION
    items = []
    for object_uuid, paths in objects:
        first = paths[0][2][0] if paths and paths[0][2] else (0.0, 0.0)
        pose, twist, accel = _kinematic_parts(t, first[0], first[1], 0.0, 0.0, 0.0)
        predicted = [t[f"{p}/PredictedPath"](
            path=[_pose(t, x, y, 0.0) for x, y in points],
            time_step=t["builtin_interfaces/msg/Duration"](sec=int(step // 1), nanosec=round(step % 1 * 1e9)),
            confidence=confidence) for confidence, step, points in paths]
        kinematics = t[f"{p}/PredictedObjectKinematics"](
            initial_pose_with_covariance=pose, initial_twist_with_covariance=twist,
            initial_acceleration_with_covariance=accel, predicted_paths=predicted)
        items.append(t[f"{p}/PredictedObject"](
            object_id=t["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(object_uuid.bytes, dtype=np.uint8)),
            existence_probability=1.0, classification=[t[f"{p}/ObjectClassification"](label=1, probability=1.0)],
            kinematics=kinematics, shape=_shape(t, p)))
    message = t[msgs.PREDICTED_OBJECTS](header=_header(t, stamp_ns, frame_id), objects=items)
    return store.serialize_cdr(message, msgs.PREDICTED_OBJECTS)


def auto_typestore():
    """A typestore with the autoware_auto IDL definitions (for writing old-style bags)."""
    from rosbags.typesys import Stores, get_typestore  # lazy: rosbags' type system: only when a bag is written

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = _types_from_schema(msgs.AUTO_TRACKED_OBJECTS, "ros2idl", msgs.auto_idl_schema())
    store.register({k: v for k, v in types.items() if k.startswith("autoware_auto")})
    return store


def write_lanelet2(lanes: list[dict], path: Path, origin: tuple[float, float] | None = None) -> None:
    """AV2-style lane segments (dicts with an AV2 map archive's fields) as a Lanelet2 OSM file.

    Points become nodes (one per distinct coordinate, so bounds that meet share nodes); a
    boundary becomes a way (one per distinct node sequence: the same one read the other way is
    that way, inverted); `origin` given: nodes carry lat/lon (UTM around the origin) and no local
    tags, else local_x/local_y/ele (and a lat/lon of 0)."""
    root = ET.Element("osm", version="0.6", generator="fmae")
    nodes: dict[tuple[float, float, float], int] = {}
    ways: dict[tuple[int, ...], int] = {}
    node_elements, way_elements, relations = [], [], []
    project = None
    if origin is not None:
        from pyproj import Transformer  # lazy: pyproj: only for Lanelet2 maps in geographic coordinates

        zone = int((origin[1] + 180) // 6) % 60 + 1
        epsg = (32600 if origin[0] >= 0 else 32700) + zone
        back = Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
        x0, y0 = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True).transform(origin[1], origin[0])
        project = lambda x, y: back.transform(x + x0, y + y0)  # noqa: E731
    next_id = [1]

    def node(p: dict) -> int:
        key = (p["x"], p["y"], p.get("z", 0.0))
        if key not in nodes:
            nodes[key] = next_id[0]
            next_id[0] += 1
            if project is None:
                element = ET.Element("node", id=str(nodes[key]), lat="0", lon="0")
                for k, v in (("local_x", key[0]), ("local_y", key[1]), ("ele", key[2])):
                    ET.SubElement(element, "tag", k=k, v=repr(float(v)))
            else:
                lon, lat = project(key[0], key[1])
                element = ET.Element("node", id=str(nodes[key]), lat=repr(lat), lon=repr(lon))
                ET.SubElement(element, "tag", k="ele", v=repr(float(key[2])))
            node_elements.append(element)
        return nodes[key]

    def way(points: list[dict], mark: str | None) -> int:
        ids = tuple(node(p) for p in points)
        key = ids if ids in ways or ids[::-1] not in ways else ids[::-1]
        if key not in ways:
            ways[key] = next_id[0]
            next_id[0] += 1
            element = ET.Element("way", id=str(ways[key]))
            for n in key:
                ET.SubElement(element, "nd", ref=str(n))
            for k, v in mark_tags(mark).items():
                ET.SubElement(element, "tag", k=k, v=v)
            way_elements.append(element)
        return ways[key]

    for lane in lanes:
        left = way(lane["left_lane_boundary"], lane.get("left_lane_mark_type"))
        right = way(lane["right_lane_boundary"], lane.get("right_lane_mark_type"))
        relation = ET.Element("relation", id=str(lane["id"]))
        ET.SubElement(relation, "member", type="way", ref=str(left), role="left")
        ET.SubElement(relation, "member", type="way", ref=str(right), role="right")
        tags = {"type": "lanelet", "subtype": SUBTYPE_OF_LANE_TYPE.get(lane["lane_type"], "road"),
                "location": "urban", "one_way": "yes"}
        if lane["is_intersection"]:
            tags["turn_direction"] = "straight"
        for k, v in tags.items():
            ET.SubElement(relation, "tag", k=k, v=v)
        relations.append(relation)
    root.extend(node_elements + way_elements + relations)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
