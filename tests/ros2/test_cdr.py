"""The direct columnar CDR reader (fmae_eval/sources/ros2/cdr.py) against rosbags' deserializer: the same
columns on the test bags and on messages with every variable part varied; a definition it was not
written for (an extra field) goes through rosbags and still ingests; messages it does not take
(big-endian, cut short) go through rosbags too, with rosbags' errors."""

from __future__ import annotations

import sqlite3
import uuid
from pathlib import Path

import numpy as np
import pytest

from fmae_eval.ingest.logs.decoding import EGO, OBJECTS, BadMessage
from fmae_eval.sources.ros2 import cdr, msgs
from fmae_eval.sources.ros2.decoders import (
    AUTOWARE,
    OBJECT_TYPES,
    _raw_objects,
    _raw_odometry,
    best_labels,
)
from fmae_eval.sources.ros2.topics import EGO_TOPIC, OBJECTS_TOPIC
from fmae_eval.synth.ros2 import _header, _kinematic_parts, auto_typestore, track_uuid
from tests.mcap.helpers import road_frames
from tests.ros2.helpers import (
    bag_messages,
    write_frames_bag,
    write_messages,
    write_scenario_bag,
)
from tests.ros2.test_round_trip import assert_same_states, ingest_pair


def assert_same_raw(a, b) -> None:
    assert type(a) is type(b)
    for field in a.__dataclass_fields__:
        x, y = getattr(a, field), getattr(b, field)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, field
            np.testing.assert_array_equal(x, y, err_msg=field)  # NaNs in the same places count as equal
        else:
            assert x == y, field


def assert_same_frames(bound, a, b) -> None:
    fa, fb = bound.frame_of(a), bound.frame_of(b)
    assert fa.track_id == fb.track_id and fa.object_type == fb.object_type and fa.stamp_ns == fb.stamp_ns
    assert fa.values.dtype == fb.values.dtype and np.array_equal(fa.values, fb.values)


def check_message(bound, data: bytes) -> int:
    """The direct reader (not its fallback) and rosbags give the same columns and frame; the object count."""
    assert bound.fast is not None, bound.typename
    if bound.kind == OBJECTS:
        direct, reference = cdr.tracked_objects(data, bound.fast == "auto"), _raw_objects(bound._decode(data))
        assert_same_raw(direct, reference)
        assert_same_frames(bound, direct, reference)
        return len(direct.uuids)
    direct, reference = cdr.odometry(data), _raw_odometry(bound._decode(data))
    assert_same_raw(direct, reference)
    assert np.array_equal(bound.ego_of(direct).values, bound.ego_of(reference).values)
    return 1


def _db3_messages(bag: Path):
    con = sqlite3.connect(bag)
    try:
        topics = {i: (name, typ) for i, name, typ in con.execute("select id, name, type from topics")}
        return [(*topics[t], data) for t, data in con.execute("select topic_id, data from messages order by id")]
    finally:
        con.close()


def test_direct_reader_matches_rosbags_on_the_test_bags(real_scenario_dir: Path, tmp_path: Path) -> None:
    kinds = {OBJECTS_TOPIC: OBJECTS, EGO_TOPIC: EGO}
    write_scenario_bag(real_scenario_dir, tmp_path / "real.mcap")
    write_scenario_bag(real_scenario_dir, tmp_path / "auto.mcap", idl=True)
    write_frames_bag(road_frames(120), tmp_path / "road.mcap")
    for name, want in (("real.mcap", "perception"), ("auto.mcap", "auto"), ("road.mcap", "perception")):
        bound, seen = {}, {"perception": 0, "auto": 0, "odometry": 0}
        for topic, typename, encoding, text, _, data in bag_messages(tmp_path / name):
            if topic not in bound:
                bound[topic] = AUTOWARE.bind(kinds[topic], typename, encoding, text.encode())
            seen[bound[topic].fast] += check_message(bound[topic], data)
        assert seen[want] >= 600 and seen["odometry"] >= 110, (name, seen)
    # a Humble .db3 (no stored definitions): the shipped ones, which have the reader's layouts
    write_scenario_bag(real_scenario_dir, tmp_path / "humble.db3", definitions=False)
    bound = {}
    for topic, typename, data in _db3_messages(tmp_path / "humble.db3"):
        if topic not in bound:
            bound[topic] = AUTOWARE.bind(kinds[topic], typename, "", b"")
        check_message(bound[topic], data)
    assert {b.fast for b in bound.values()} == {"perception", "odometry"}


def _varied_message(store, package: str, rng: np.random.Generator, n: int, uniform: bool, stamp_ns: int,
                    frame_id: str = "map", points: list[list[int]] | None = None) -> bytes:
    """TrackedObjects whose objects differ in every variable part (unless `uniform`): 0-3 classifications
    (ties and NaN probabilities among them), footprints of 0-5 points, for autoware_auto 0-2 shapes, all
    three orientation availabilities. `points`: object i's shapes have these footprint point counts
    (one shape for autoware_perception_msgs), and uuid bytes 4-7 are zero (they read as a count of 0)."""
    t = store.types
    g = "geometry_msgs/msg/"
    objects = []
    n = n if points is None else len(points)
    for i in range(n):
        n_class = 2 if uniform else int(rng.integers(0, 4))
        probs = rng.choice([0.1, 0.3, 0.3, float("nan"), -2.0, 0.9], size=n_class)
        classes = [t[f"{package}/ObjectClassification"](label=int(rng.integers(0, 9)), probability=float(p))
                   for p in probs]
        x, y, yaw, vx, vy = (float(v) for v in rng.normal(0, 30, size=5))
        pose, twist, accel = _kinematic_parts(t, x, y, yaw, vx, vy)
        kinematics = t[f"{package}/TrackedObjectKinematics"](
            pose_with_covariance=pose, twist_with_covariance=twist, acceleration_with_covariance=accel,
            orientation_availability=2 if uniform else int(rng.integers(0, 3)), is_stationary=bool(i % 2))

        def shape(count: int):
            return t[f"{package}/Shape"](type=2, footprint=t[g + "Polygon"](points=[
                t[g + "Point32"](x=float(a), y=float(b), z=0.5) for a, b in rng.normal(size=(count, 2))]),
                dimensions=t[g + "Vector3"](x=4.0, y=2.0, z=1.5))

        counts = points[i] if points is not None else [0] * (1 if uniform or package == msgs.PERCEPTION else
                                                             int(rng.integers(0, 3)))
        if points is None and not uniform:
            counts = [int(rng.integers(0, 6)) for _ in counts]
        shapes = shape(counts[0]) if package == msgs.PERCEPTION else [shape(c) for c in counts]
        uuid = bytearray(track_uuid(f"{stamp_ns}-{i}").bytes)
        if points is not None:
            uuid[4:8] = bytes(4)
        objects.append(t[f"{package}/TrackedObject"](
            object_id=t["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(bytes(uuid), dtype=np.uint8)),
            existence_probability=0.5, classification=classes, kinematics=kinematics, shape=shapes))
    message = t[f"{package}/TrackedObjects"](header=_header(t, stamp_ns, frame_id), objects=objects)
    return bytes(store.serialize_cdr(message, f"{package}/TrackedObjects"))


@pytest.mark.parametrize("package", [msgs.PERCEPTION, msgs.AUTO_PERCEPTION])
def test_direct_reader_matches_rosbags_on_varied_objects(package: str) -> None:
    store = msgs.typestore() if package == msgs.PERCEPTION else auto_typestore()
    typename = f"{package}/TrackedObjects"
    schema = msgs.msg_schema(typename).encode() if package == msgs.PERCEPTION else msgs.auto_idl_schema().encode()
    bound = AUTOWARE.bind(OBJECTS, typename, "ros2msg" if package == msgs.PERCEPTION else "ros2idl", schema)
    rng = np.random.default_rng(3)
    cases = [(0, False), (1, False), (7, False), (40, False), (1, True), (40, True), (9, True), (25, False)]
    for k, (n, uniform) in enumerate(cases):
        bound.map_frame = ("map", "map_x", "m", "odom_map")[k % 4]  # header lengths move every alignment
        check_message(bound, _varied_message(store, package, rng, n, uniform, 1_700_000_000_000_000_000 + k,
                                             bound.map_frame))
    bound.map_frame = "map"
    # objects whose sizes add up to the stride of the second one while their parts differ: every
    # object's counts are checked where the stride puts them, so these go to the walk
    traps = [[[2], [2], [0], [4]], [[2], [2], [2], [0], [4]]] if package == msgs.PERCEPTION else \
        [[[0], [0], [], [0, 0]], [[0], [0], [0], [], [0, 0]], [[1], [1], [], [1, 1]]]
    for points in traps:
        check_message(bound, _varied_message(store, package, rng, 0, True, 7, points=points))
    # uniform objects but for the last (the stride checks every object; this one sends it back to the walk)
    uniform = _varied_message(store, package, rng, 12, True, 5)
    reference = _raw_objects(store.deserialize_cdr(uniform, typename))
    assert_same_raw(cdr.tracked_objects(uniform, package == msgs.AUTO_PERCEPTION), reference)
    t = store.types
    message = store.deserialize_cdr(uniform, typename)
    last = message.objects[-1]
    last.classification.append(t[f"{package}/ObjectClassification"](label=7, probability=0.95))
    data = bytes(store.serialize_cdr(message, typename))
    direct = cdr.tracked_objects(data, package == msgs.AUTO_PERCEPTION)
    assert_same_raw(direct, _raw_objects(store.deserialize_cdr(data, typename)))
    assert list(direct.class_counts) == [2] * 11 + [3]
    assert bound.frame_of(direct).object_type[-1] == "pedestrian"


def test_best_labels_is_the_first_most_probable_classification() -> None:
    rng = np.random.default_rng(11)
    for uniform in (False, True):
        counts = np.full(300, 3) if uniform else rng.integers(0, 5, size=300)
        labels = rng.integers(0, 9, size=int(counts.sum())).astype(np.uint8)
        probs = rng.choice([0.2, 0.5, 0.5, float("nan"), -1.0, -3.0, 0.7], size=len(labels)).astype(np.float32)
        got = best_labels(counts, labels, probs)
        start = 0
        for i, count in enumerate(counts):
            best, label = -1.0, 0  # the loop the rule is stated as
            for lab, p in zip(labels[start:start + count], probs[start:start + count]):
                if p > best:
                    best, label = float(p), int(lab)
            start += count
            assert got[i] == label, (i, labels[start - count:start], probs[start - count:start])
    assert OBJECT_TYPES.get(8, "unknown") == "unknown"


def test_uuid_string_is_the_canonical_form() -> None:
    rng = np.random.default_rng(5)
    for raw in [bytes(16), bytes([255] * 16), *(rng.bytes(16) for _ in range(200))]:
        assert cdr.uuid_string(raw) == str(uuid.UUID(bytes=raw))


EXTRA = "float32 tracker_score\n"


def _with_extra_field(bag: Path) -> Path:
    """The bag again with a TrackedObject definition of one more field (after existence_probability)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in msgs._MSG.items():
        if name == "TrackedObject":
            text = text.replace("float32 existence_probability\n", "float32 existence_probability\n" + EXTRA)
        types.update(get_types_from_msg(text, f"{msgs.PERCEPTION}/{name}"))
    store.register(types)
    standard, t = msgs.typestore(), store.types
    messages = []
    for topic, typename, encoding, text, log_time, data in bag_messages(bag):
        if topic == OBJECTS_TOPIC:
            old = standard.deserialize_cdr(data, typename)
            objects = [t[f"{msgs.PERCEPTION}/TrackedObject"](
                object_id=o.object_id, existence_probability=o.existence_probability, tracker_score=0.75,
                classification=o.classification, kinematics=o.kinematics, shape=o.shape) for o in old.objects]
            data = bytes(store.serialize_cdr(t[typename](header=old.header, objects=objects), typename))
        messages.append((topic, typename, encoding, text, log_time, data))
    schema = store.generate_msgdef(msgs.TRACKED_OBJECTS, ros_version=2)[0]
    assert EXTRA.strip() in schema
    out = bag.with_name("extra_field.mcap")
    return write_messages(messages, out, {OBJECTS_TOPIC: (msgs.TRACKED_OBJECTS, "ros2msg", schema)})


def test_other_definition_goes_through_rosbags_and_still_ingests(real_scenario_dir: Path, tmp_path: Path) -> None:
    av2_db, ros_db, av2_id, window, _ = ingest_pair(real_scenario_dir, tmp_path, tmp_path / "standard.mcap",
                                                    rewrite=_with_extra_field)
    assert_same_states(av2_db, ros_db, av2_id, window)
    bag = tmp_path / "extra_field.mcap"
    (_, typename, encoding, text, _, data), = [m for m in bag_messages(bag) if m[0] == OBJECTS_TOPIC][:1]
    bound = AUTOWARE.bind(OBJECTS, typename, encoding, text.encode())
    assert bound.fast is None  # the field list is not the reader's: rosbags decodes every message
    assert cdr.layout(bound.store, typename) != cdr.PERCEPTION_TRACKED_OBJECTS
    with pytest.raises(cdr.NotFast):  # read as the standard layout, the bytes do not add up
        cdr.tracked_objects(data, False)
    assert bound.raw_objects(data).uuids  # and rosbags reads it


def test_messages_the_reader_does_not_take_go_through_rosbags(real_scenario_dir: Path, tmp_path: Path) -> None:
    bag = tmp_path / "real.mcap"
    write_scenario_bag(real_scenario_dir, bag)
    messages = bag_messages(bag)
    store = msgs.typestore()
    for topic, kind, typename in ((OBJECTS_TOPIC, OBJECTS, msgs.TRACKED_OBJECTS), (EGO_TOPIC, EGO, msgs.ODOMETRY)):
        _, _, encoding, text, _, data = next(m for m in messages if m[0] == topic)
        bound = AUTOWARE.bind(kind, typename, encoding, text.encode())
        big = bytes(store.serialize_cdr(store.deserialize_cdr(data, typename), typename, little_endian=False))
        assert big[:2] == b"\x00\x00"
        reader = cdr.tracked_objects if kind == OBJECTS else cdr.odometry
        with pytest.raises(cdr.NotFast):
            reader(big, False) if kind == OBJECTS else reader(big)
        if kind == OBJECTS:
            assert_same_frames(bound, bound.raw_objects(big), bound.raw_objects(data))
            decode = bound.frame
        else:
            assert np.array_equal(bound.ego(big).values, bound.ego(data).values)
            decode = bound.ego
        for cut in (len(data) - 50, len(data) // 2, 30, 10):
            with pytest.raises(BadMessage, match=f"malformed {typename} message"):
                decode(data[:cut])
        with pytest.raises(BadMessage, match="malformed.*size mismatch"):
            decode(data + bytes(8))  # more than CDR's 3 bytes of padding after the message
        assert np.array_equal(decode(data + bytes(3)).values, decode(data).values)  # padding CDR allows
