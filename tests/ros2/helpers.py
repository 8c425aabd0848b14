"""Autoware-style bags and Lanelet2 maps built from AV2 scenarios, for the ROS 2 tests."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from fmae_eval.sources.ros2 import msgs
from fmae_eval.sources.ros2.topics import EGO_TOPIC, OBJECTS_TOPIC, PREDICTIONS_TOPIC
from fmae_eval.synth.ros2 import (
    BagWriter,
    auto_typestore,
    odometry,
    track_uuid,
    tracked_objects,
    write_lanelet2,
    write_metadata,
)

STEP_NS = 100_000_000
OBJECTS_LATENCY_NS = 50_000_000  # log time = header.stamp + this: ingest must use the stamp
EGO_LATENCY_NS = 5_000_000


def scenario_rows(scenario_dir: Path) -> list[dict]:
    return pq.read_table(next(scenario_dir.glob("scenario_*.parquet"))).to_pylist()


def scenario_lanes(scenario_dir: Path) -> list[dict]:
    return list(json.loads(next(scenario_dir.glob("log_map_archive_*.json")).read_text())["lane_segments"].values())


def write_scenario_map(scenario_dir: Path, out: Path, origin: tuple[float, float] | None = None) -> Path:
    write_lanelet2(scenario_lanes(scenario_dir), out, origin)
    return out


ODOMETRY_HZ_DECOY_M = 100.0  # the odometry between the 10 Hz steps is this far off: the aligner must not take it


def write_scenario_bag(scenario_dir: Path, out: Path, *, frame_id: str = "map", idl: bool = False,
                       definitions: bool = True, predictions: dict[int, bytes] | None = None,
                       odometry_hz: int = 10) -> dict:
    """The AV2 scenario as an Autoware bag: its AV as Odometry, the other tracks as TrackedObjects
    (one message per timestep, stamped start + step * 100 ms, logged 50 ms later), to `out`
    (`.mcap`, `.db3`, or a folder: a rosbag2 folder holding one .mcap). `idl`: autoware_auto
    TrackedObjects with an IDL schema. `predictions`: step -> a PredictedObjects message logged then.
    `odometry_hz` 50: four more odometry messages between steps (every 20 ms), each
    ODOMETRY_HZ_DECOY_M off in x, so that only the one at the step's stamp gives the AV2 state."""
    rows = scenario_rows(scenario_dir)
    start = int(rows[0]["start_timestamp"])
    by_step: dict[int, list[dict]] = {}
    for row in rows:
        by_step.setdefault(row["timestep"], []).append(row)
    folder = None
    if out.suffix not in (".mcap", ".db3"):
        folder = out
        folder.mkdir(parents=True, exist_ok=True)
        out = folder / f"{folder.name}_0.mcap"
    store = auto_typestore() if idl else msgs.typestore()
    bag = BagWriter(out, definitions=definitions)
    if idl:
        bag.add(OBJECTS_TOPIC, msgs.AUTO_TRACKED_OBJECTS, "ros2idl", msgs.auto_idl_schema())
    else:
        bag.add(OBJECTS_TOPIC, msgs.TRACKED_OBJECTS)
    bag.add(EGO_TOPIC, msgs.ODOMETRY)
    if predictions is not None:
        bag.add(PREDICTIONS_TOPIC, msgs.PREDICTED_OBJECTS)
    package = msgs.AUTO_PERCEPTION if idl else msgs.PERCEPTION
    messages = []
    for step in sorted(by_step):
        stamp = start + step * STEP_NS
        objects = []
        for row in by_step[step]:
            values = (row["position_x"], row["position_y"], row["heading"], row["velocity_x"], row["velocity_y"])
            if row["track_id"] == "AV":
                messages.append((stamp + EGO_LATENCY_NS, EGO_TOPIC, odometry(store, stamp, *values, frame_id=frame_id)))
                between = STEP_NS * 10 // odometry_hz
                for k in range(1, odometry_hz // 10):
                    decoy = (values[0] + ODOMETRY_HZ_DECOY_M, *values[1:])
                    messages.append((stamp + k * between + EGO_LATENCY_NS, EGO_TOPIC,
                                     odometry(store, stamp + k * between, *decoy, frame_id=frame_id)))
            else:
                objects.append((track_uuid(row["track_id"]), row["object_type"], *values))
        messages.append((stamp + OBJECTS_LATENCY_NS, OBJECTS_TOPIC,
                         tracked_objects(store, stamp, objects, frame_id=frame_id, package=package)))
        if predictions is not None and step in predictions:
            messages.append((stamp + OBJECTS_LATENCY_NS + 1, PREDICTIONS_TOPIC, predictions[step]))
    for log_time, topic, data in sorted(messages, key=lambda m: m[0]):
        bag.write(topic, log_time, data)
    bag.close()
    if folder is not None:
        write_metadata(folder, [out.name])
    return {"city": rows[0]["city"], "focal": rows[0]["focal_track_id"], "start_ns": start,
            "scenario_id": rows[0]["scenario_id"], "focal_uuid": str(track_uuid(rows[0]["focal_track_id"]))}


def write_frames_bag(frames, out: Path, chunk_size: int = 16_384, ego: str = "AV", frame_id: str = "map") -> Path:
    """fmae-profile frames (tests.mcap.helpers.road_frames) as an Autoware .mcap bag: `ego` as Odometry."""
    store = msgs.typestore()
    bag = BagWriter(out, chunk_size=chunk_size)
    bag.add(OBJECTS_TOPIC, msgs.TRACKED_OBJECTS)
    bag.add(EGO_TOPIC, msgs.ODOMETRY)
    for frame in frames:
        stamp = frame.timestamp_ns
        objects = []
        for i, track in enumerate(frame.track_id):
            values = (frame.position_x[i], frame.position_y[i], frame.heading[i], frame.velocity_x[i],
                      frame.velocity_y[i])
            if track == ego:
                bag.write(EGO_TOPIC, stamp + EGO_LATENCY_NS, odometry(store, stamp, *values, frame_id=frame_id))
            else:
                objects.append((track_uuid(track), frame.object_type[i], *values))
        bag.write(OBJECTS_TOPIC, stamp + OBJECTS_LATENCY_NS, tracked_objects(store, stamp, objects, frame_id=frame_id))
    bag.close()
    return out


def lane_dicts(lanes) -> list[dict]:
    """profile.LaneSegment objects as AV2 map-archive dicts."""
    def points(boundary):
        return [{"x": p.x, "y": p.y, "z": p.z} for p in boundary]

    return [{"id": lane.id, "is_intersection": lane.is_intersection, "lane_type": lane.lane_type,
             "left_lane_boundary": points(lane.left_lane_boundary), "right_lane_boundary": points(lane.right_lane_boundary),
             "successors": lane.successors, "predecessors": lane.predecessors,
             "left_lane_mark_type": lane.left_lane_mark_type, "right_lane_mark_type": lane.right_lane_mark_type,
             "left_neighbor_id": lane.left_neighbor_id, "right_neighbor_id": lane.right_neighbor_id} for lane in lanes]


def bag_messages(bag: Path) -> list[tuple[str, str, str, str, int, bytes]]:
    """An MCAP bag's messages as (topic, type, schema encoding, schema text, log time, data), in log-time order."""
    from mcap.reader import make_reader

    with open(bag, "rb") as stream:
        return [(channel.topic, schema.name, schema.encoding, schema.data.decode(), message.log_time, message.data)
                for schema, channel, message in make_reader(stream).iter_messages(log_time_order=True)]


def write_messages(messages, out: Path, schemas: dict[str, tuple[str, str, str]] | None = None) -> Path:
    """`bag_messages` rows as an .mcap bag (with BagWriter); `schemas`: topic -> (type, encoding, text) instead."""
    bag = BagWriter(out)
    for topic, typename, encoding, text, _, _ in messages:
        if topic not in bag.topics:
            bag.add(topic, *(schemas or {}).get(topic, (typename, encoding, text)))
    for topic, _, _, _, log_time, data in messages:
        bag.write(topic, log_time, data)
    bag.close()
    return out
