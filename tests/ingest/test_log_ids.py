"""Window ids cannot collide silently (issue 22 #6): a log without a log_id record is identified by its
bytes (its file stem and content hash), and a window whose id exists from another source_uri is a
collision row in ingest_errors with exit code 1, never "already present"."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.synth.ros2 import write_lanelet2
from tests.consistency import assert_consistent
from tests.helpers import query_rows
from tests.mcap.helpers import road_frames, road_lanes, write_road_log
from tests.ros2.helpers import lane_dicts, write_frames_bag

runner = CliRunner()



def _drive(seed: float) -> list:
    """Road frames at the same times; `seed` moves every track along the road (a different drive)."""
    frames = road_frames(300)
    for frame in frames:
        frame.position_x = [x + seed for x in frame.position_x]
    return frames


def _ingest_ros2(bag: Path, db: Path, osm: Path):
    return runner.invoke(app, ["ingest", "ros2", str(bag), "--map", str(osm), "--db", str(db), "--city", "austin"])


def _osm(tmp_path: Path) -> Path:
    osm = tmp_path / "road.osm"
    write_lanelet2(lane_dicts(road_lanes()), osm)
    return osm


def test_two_logs_of_one_name_without_log_id_are_two_logs(tmp_path: Path) -> None:
    """Two simulator drives, both drive.mcap, in different folders, same clock: the second is ingested
    (it was skipped as "already present", rc 0), and each again is already present."""
    first, second = tmp_path / "a" / "drive.mcap", tmp_path / "b" / "drive.mcap"
    for path, seed in ((first, 0.0), (second, 7.0)):
        path.parent.mkdir()
        write_frames_bag(_drive(seed), path)
    osm, db = _osm(tmp_path), tmp_path / "logs.duckdb"
    assert _ingest_ros2(first, db, osm).exit_code == 0
    windows = query_rows(db, "select count(*) from scenarios")[0][0]
    result = _ingest_ros2(second, db, osm)
    assert result.exit_code == 0 and "already present" not in result.output, result.output
    assert query_rows(db, "select count(*) from scenarios")[0][0] == 2 * windows
    by_log = query_rows(db, "select split_part(source_uri, '#', 1), count(*) from scenarios group by 1 order by 1")
    assert by_log == [(str(first), windows), (str(second), windows)]
    for bag in (first, second):
        again = _ingest_ros2(bag, db, osm)
        assert again.exit_code == 0 and f"{windows} already present" in again.output, again.output
    assert query_rows(db, "select count(*) from ingest_errors") == [(0,)]
    assert_consistent(db)


def test_a_window_id_from_another_log_is_a_collision(tmp_path: Path) -> None:
    """Two different logs whose log_id records agree ("sim"), with the same times: the second log's
    windows are collision rows naming the first log, exit code 1, nothing of it written."""
    first, second = tmp_path / "a" / "drive.mcap", tmp_path / "b" / "drive.mcap"
    for path, seed in ((first, 0.0), (second, 7.0)):
        path.parent.mkdir()
        write_road_log(path, _drive(seed))  # log_id = the stem: "drive" for both
    db = tmp_path / "logs.duckdb"
    assert runner.invoke(app, ["ingest", "mcap", str(first), "--db", str(db)]).exit_code == 0
    kept = query_rows(db, "select scenario_id, source_uri, position_x from object_states join scenarios using (scenario_id) "
                     "order by all")
    result = runner.invoke(app, ["ingest", "mcap", str(second), "--db", str(db)])
    assert result.exit_code == 1, result.output
    assert "already present" not in result.output
    errors = query_rows(db, "select source_uri, stage, error from ingest_errors")
    windows = query_rows(db, "select count(*) from scenarios")[0][0]
    assert len(errors) == windows and all(e[1] == "discover" for e in errors)
    assert all(e[0].startswith(f"{second}#") and f"already in the database from {first}#" in e[2] for e in errors)
    assert "give the logs distinct log_id metadata" in errors[0][2]
    assert query_rows(db, "select scenario_id, source_uri, position_x from object_states join scenarios using (scenario_id) "
                     "order by all") == kept
    assert_consistent(db)


def test_a_log_copied_elsewhere_is_the_same_log(tmp_path: Path) -> None:
    """A copy of a log without log_id has the same windows: given again from its new place they are a
    collision (said, exit 1), never a second copy of the drive."""
    first = tmp_path / "a" / "drive.mcap"
    first.parent.mkdir()
    write_frames_bag(_drive(0.0), first)
    copy = tmp_path / "moved" / "drive.mcap"
    copy.parent.mkdir()
    shutil.copyfile(first, copy)
    osm, db = _osm(tmp_path), tmp_path / "logs.duckdb"
    assert _ingest_ros2(first, db, osm).exit_code == 0
    windows = query_rows(db, "select count(*) from scenarios")[0][0]
    result = _ingest_ros2(copy, db, osm)
    assert result.exit_code == 1 and f"{windows} failed ({windows} discover)" in result.output, result.output
    assert query_rows(db, "select count(*) from scenarios")[0][0] == windows
    assert_consistent(db)
