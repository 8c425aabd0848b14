"""The bag forms and the bad cases of `fmae ingest ros2`: an IDL-schema (autoware_auto) bag, a Humble
.db3 bag without definitions, objects in another frame, a map without local coordinates, a
truncated bag, and the command line."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.errors import FmaeError
from fmae_eval.ingest.lanelet2 import read_lanelet2
from fmae_eval.ingest.logs.stream import LogSettings, MapVersion
from fmae_eval.sources.ros2 import msgs
from fmae_eval.sources.ros2.bags import BagReader
from fmae_eval.sources.ros2.topics import EGO_TOPIC, OBJECTS_TOPIC
from fmae_eval.synth.ros2 import BagWriter, track_uuid, write_lanelet2, write_metadata
from tests.consistency import assert_consistent
from tests.mcap.helpers import road_frames, road_lanes
from tests.ros2.helpers import (
    bag_messages,
    lane_dicts,
    write_frames_bag,
    write_messages,
    write_scenario_bag,
    write_scenario_map,
)
from tests.ros2.test_round_trip import assert_same_states, ingest_pair

runner = CliRunner()


def _rows(db: Path, sql: str, params=()) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql, list(params)).fetchall()
    finally:
        con.close()


def test_idl_schema_bag(real_scenario_dir: Path, tmp_path: Path) -> None:
    """autoware_auto_perception_msgs TrackedObjects, its definition stored as ros2idl (another field order)."""
    av2_db, ros_db, av2_id, window, _ = ingest_pair(real_scenario_dir, tmp_path, tmp_path / "auto.mcap", idl=True)
    assert_same_states(av2_db, ros_db, av2_id, window)


def test_db3_bag_without_definitions(real_scenario_dir: Path, tmp_path: Path) -> None:
    """A Humble .db3 bag stores no definitions: the shipped ones decode it."""
    bag = tmp_path / "humble.db3"
    av2_db, ros_db, av2_id, window, _ = ingest_pair(real_scenario_dir, tmp_path, bag, definitions=False)
    assert "message_definitions" not in {r[0] for r in _sqlite_tables(bag)}
    assert_same_states(av2_db, ros_db, av2_id, window)



def test_db3_bag_whose_path_has_uri_characters(real_scenario_dir: Path, tmp_path: Path) -> None:
    """`?`, `#` and `%` in a bag's folder are part of its path, not of SQLite's URI (issue 22)."""
    folder = tmp_path / "drive?mode=rwc#1%20"
    folder.mkdir()
    av2_db, ros_db, av2_id, window, _ = ingest_pair(real_scenario_dir, tmp_path, folder / "humble.db3", definitions=False)
    assert_same_states(av2_db, ros_db, av2_id, window)

def _sqlite_tables(path: Path) -> list[tuple]:
    import sqlite3

    con = sqlite3.connect(path)
    try:
        return con.execute("select name from sqlite_master where type = 'table'").fetchall()
    finally:
        con.close()


def test_objects_in_another_frame(real_scenario_dir: Path, tmp_path: Path) -> None:
    bag = tmp_path / "base_link.mcap"
    write_scenario_bag(real_scenario_dir, bag, frame_id="base_link")
    osm = write_scenario_map(real_scenario_dir, tmp_path / "map.osm")
    db = tmp_path / "frame.duckdb"
    result = runner.invoke(app, ["ingest", "ros2", str(bag), "--map", str(osm), "--db", str(db), "--city", "pittsburgh"])
    assert result.exit_code == 1, result.output
    errors = _rows(db, "select source_uri, scenario_id, stage, error from ingest_errors")
    assert len(errors) == 1 and errors[0][1] is None and errors[0][2] == "validate"
    assert "in frame 'base_link', not the map frame 'map'" in errors[0][3] and "--map-frame" in errors[0][3]
    assert _rows(db, "select count(*) from scenarios") == [(0,)]
    assert_consistent(db)


def test_map_without_local_coordinates(real_scenario_dir: Path, tmp_path: Path) -> None:
    origin = (40.4406, -79.9959)
    osm = write_scenario_map(real_scenario_dir, tmp_path / "latlon.osm", origin=origin)
    with pytest.raises(FmaeError, match="no local_x/local_y tags.*--map-origin LAT,LON"):
        read_lanelet2(osm)
    bag = tmp_path / "bag.mcap"
    write_scenario_bag(real_scenario_dir, bag)
    result = runner.invoke(app, ["ingest", "ros2", str(bag), "--map", str(osm), "--db", str(tmp_path / "x.duckdb")])
    assert result.exit_code == 2 and "--map-origin" in result.output, result.output
    local = read_lanelet2(write_scenario_map(real_scenario_dir, tmp_path / "local.osm"))
    projected = read_lanelet2(osm, origin)
    assert [lane.id for lane in projected.lanes] == [lane.id for lane in local.lanes]
    for a, b in zip(projected.lanes, local.lanes):
        assert a.successors == b.successors and a.left_neighbor_id == b.left_neighbor_id
        for p, q in zip(a.left_lane_boundary + a.right_lane_boundary, b.left_lane_boundary + b.right_lane_boundary):
            assert abs(p["x"] - q["x"]) < 1e-6 and abs(p["y"] - q["y"]) < 1e-6


def _road_map(tmp_path: Path) -> Path:
    osm = tmp_path / "road.osm"
    write_lanelet2(lane_dicts(road_lanes()), osm)
    return osm


def test_truncated_bag_keeps_the_windows_before_the_damage(tmp_path: Path) -> None:
    bag = write_frames_bag(road_frames(400), tmp_path / "cut.mcap")
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) * 6 // 10])
    db = tmp_path / "cut.duckdb"
    result = runner.invoke(app, ["ingest", "ros2", str(bag), "--map", str(_road_map(tmp_path)), "--db", str(db),
                                 "--city", "austin"])
    assert result.exit_code == 1, result.output
    errors = _rows(db, "select source_uri, scenario_id, error from ingest_errors")
    assert len(errors) == 1 and errors[0][0] == str(bag) and errors[0][1] is None
    assert "truncated or corrupt at byte offset" in errors[0][2] and "windows that end before it" in errors[0][2]
    windows = _rows(db, "select num_timesteps, source from scenarios")
    assert len(windows) >= 2 and all(w == (110, "ros2") for w in windows)  # no history-only window of a cut bag
    assert "truncated" in result.output
    assert_consistent(db)


def test_objects_topic_without_a_message_is_one_line(tmp_path: Path) -> None:
    """Issue 22 #15: the objects topic is declared but carries no message (the ego topic does): a
    TypeError in the aligner before; now the bag's one ingest_errors row names it and the topic."""
    messages = bag_messages(write_frames_bag(road_frames(200), tmp_path / "full.mcap"))
    bag = BagWriter(tmp_path / "silent.mcap")
    for topic, typename, encoding, text, _, _ in messages:
        if topic not in bag.topics:
            bag.add(topic, typename, encoding, text)
    for topic, _, _, _, log_time, data in messages:
        if topic != OBJECTS_TOPIC:
            bag.write(topic, log_time, data)
    bag.close()
    db = tmp_path / "silent.duckdb"
    result = runner.invoke(app, ["ingest", "ros2", str(tmp_path / "silent.mcap"), "--map", str(_road_map(tmp_path)),
                                 "--db", str(db), "--city", "austin"])
    assert result.exit_code == 1 and not isinstance(result.exception, TypeError), result.output
    errors = _rows(db, "select source_uri, scenario_id, stage, error from ingest_errors")
    assert errors == [(str(tmp_path / "silent.mcap"), None, "read_log",
                       f"no tracked objects on topic {OBJECTS_TOPIC} (no message on it); pass --objects-topic")]
    assert _rows(db, "select count(*) from scenarios") == [(0,)]
    assert_consistent(db)


def test_cli_road_bag_with_folder_and_ego(tmp_path: Path) -> None:
    folder = tmp_path / "road_bag"
    folder.mkdir()
    write_frames_bag(road_frames(300), folder / "road_bag_0.mcap")
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
                                          "  relative_file_paths:\n    - road_bag_0.mcap\n")
    db = tmp_path / "road.duckdb"
    args = ["ingest", "ros2", str(folder), "--map", str(_road_map(tmp_path)), "--db", str(db), "--city", "austin"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "windows ingested" in result.output and "60 lane segments" in result.output
    focal = _rows(db, "select distinct focal_track_id from scenarios")
    assert {f for (f,) in focal} <= {str(track_uuid(t)) for t in ("11", "12", "13", "14")}
    assert _rows(db, "select count(*) from object_states where track_id = 'AV'")[0][0] > 0
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "already present" in again.output
    other = runner.invoke(app, [*args[:-4], "--db", str(tmp_path / "noego.duckdb"), "--city", "austin",
                                "--ego-topic", "/nothing"])
    assert other.exit_code == 0 and "no ego on /nothing" in other.output, other.output
    assert_consistent(db)


@pytest.mark.parametrize(("listing", "kind"), [("\n    - [road_bag_0.mcap]\n", "a list"),
                                             ("\n    - {name: road_bag_0.mcap}\n", "a mapping"),
                                             (" 3\n", "int '3'"), ("\n    - 7\n", "int '7'")])
def test_a_nested_relative_file_paths_is_one_plain_line(tmp_path: Path, listing: str, kind: str) -> None:
    """Issue 22 #20: a list inside relative_file_paths leaked Python's TypeError text
    ("unsupported operand type(s) for /"); the error now says what the entry holds."""
    folder = tmp_path / "road_bag"
    folder.mkdir()
    write_frames_bag(road_frames(120), folder / "road_bag_0.mcap")
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
                                          f"  relative_file_paths:{listing}")
    db = tmp_path / "nested.duckdb"
    result = runner.invoke(app, ["ingest", "ros2", str(folder), "--map", str(_road_map(tmp_path)), "--db", str(db),
                                 "--city", "austin"])
    assert result.exit_code == 1, result.output
    errors = _rows(db, "select error from ingest_errors")
    assert errors == [(f"metadata.yaml of {folder}: relative_file_paths holds {kind} where a list of file names is "
                       "expected; list the bag's files there, one name each",)], errors


def _split_into_folder(bag: Path, parts: int = 2) -> Path:
    """The bag as a rosbag2 folder of `parts` .mcap files, the messages in log-time order across them."""
    messages = bag_messages(bag)
    folder = bag.with_name("split_bag")
    folder.mkdir()
    names = []
    for k in range(parts):
        names.append(f"split_bag_{k}.mcap")
        write_messages(messages[k * len(messages) // parts:(k + 1) * len(messages) // parts], folder / names[-1])
    write_metadata(folder, names)
    return folder


def test_rosbag2_folder_of_two_mcap_files_read_in_order(real_scenario_dir: Path, tmp_path: Path) -> None:
    av2_db, ros_db, av2_id, window, facts = ingest_pair(real_scenario_dir, tmp_path, tmp_path / "whole.mcap",
                                                        rewrite=_split_into_folder)
    assert_same_states(av2_db, ros_db, av2_id, window)
    folder = tmp_path / "split_bag"
    assert sorted(p.name for p in folder.glob("*.mcap")) == ["split_bag_0.mcap", "split_bag_1.mcap"]
    # the order is metadata.yaml's, not the names': listed the other way, the second half comes first
    write_metadata(folder, ["split_bag_1.mcap", "split_bag_0.mcap"])
    db = tmp_path / "reversed.duckdb"
    summary = api.ingest_ros2([folder], db, map_path=tmp_path / "lanelet2_map.osm", focal=facts["focal_uuid"],
                              city=facts["city"])
    assert summary.failed == 1 and summary.ingested == 0
    (error,), = _rows(db, "select error from ingest_errors")
    assert "split_bag_0.mcap" in error and "goes back" in error, error
    assert_consistent(db)


def _as_rosbags_db3(bag: Path) -> Path:
    """The bag rewritten by rosbags' own rosbag2 writer (format 9, sqlite3): a folder whose .db3 stores
    the definitions in its message_definitions table (Iron and later), as the .mcap had them."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    folder = bag.with_name("iron_bag")
    connections = {}
    with Writer(folder, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        for topic, typename, _, text, log_time, data in bag_messages(bag):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, typename, msgdef=text, rihs01="RIHS01_" + "0" * 64)
            writer.write(connections[topic], log_time, data)
    return folder


@pytest.mark.parametrize("idl", [False, True])
def test_db3_bag_with_stored_definitions(real_scenario_dir: Path, tmp_path: Path, idl: bool) -> None:
    """A .db3 written by rosbags' rosbag2 writer keeps the definitions (ros2msg, or ros2idl for
    autoware_auto): fmae decodes from them, with the direct reader where they are its layouts."""
    av2_db, ros_db, av2_id, window, _ = ingest_pair(real_scenario_dir, tmp_path, tmp_path / "drive.mcap",
                                                    rewrite=_as_rosbags_db3, idl=idl)
    assert_same_states(av2_db, ros_db, av2_id, window)
    db3 = tmp_path / "iron_bag" / "iron_bag.db3"
    con = sqlite3.connect(db3)
    try:
        stored = dict(con.execute("select topic_type, encoding from message_definitions").fetchall())
    finally:
        con.close()
    objects = msgs.AUTO_TRACKED_OBJECTS if idl else msgs.TRACKED_OBJECTS
    assert stored == {objects: "ros2idl" if idl else "ros2msg", msgs.ODOMETRY: "ros2msg"}
    settings = LogSettings(objects_topic=OBJECTS_TOPIC, ego_topic=EGO_TOPIC, static_map=MapVersion(0, 0, []))
    reader = BagReader(tmp_path / "iron_bag", settings)
    reader.open()
    try:
        list(reader.events())
        fast = sorted(bound.fast for _, bound in reader._decoders.values())
    finally:
        reader.close()
    assert fast == sorted(["auto" if idl else "perception", "odometry"])


def test_50_hz_odometry_aligned_to_the_10_hz_frames(real_scenario_dir: Path, tmp_path: Path) -> None:
    """Odometry every 20 ms: each step takes the one nearest its stamp (the others are 100 m off)."""
    av2_db, ros_db, av2_id, window, _ = ingest_pair(real_scenario_dir, tmp_path, tmp_path / "fast_ego.mcap",
                                                    odometry_hz=50)
    assert_same_states(av2_db, ros_db, av2_id, window)
    assert len([m for m in bag_messages(tmp_path / "fast_ego.mcap") if m[0] == EGO_TOPIC]) == 5 * 110
    assert _rows(ros_db, "select count(*) from object_states where scenario_id = ? and track_id = 'AV'",
                 [window]) == [(110,)]
