"""The bag forms and the bad cases of `fmae ingest ros2`: an IDL-schema (autoware_auto) bag, a Humble
.db3 bag without definitions, objects in another frame, a map without local coordinates, a
truncated bag, and the command line."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.db import connect
from fmae_eval.errors import FmaeError
from fmae_eval.ros2.lanelet2 import read_lanelet2
from fmae_eval.ros2.write import track_uuid, write_lanelet2
from tests.consistency import assert_consistent
from tests.mcap.helpers import road_frames, road_lanes
from tests.ros2.helpers import lane_dicts, write_frames_bag, write_scenario_bag, write_scenario_map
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
