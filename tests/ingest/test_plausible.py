"""Nothing implausible is stored by ingest, whichever source read it: coordinates beyond the bound
(|x|, |y| < 1e7 m, fmae_eval/constants.py) and timesteps other than 0..n-1 are refused by the one
writer, per scenario, with a one-line reason naming the file; the database passes `fmae check`."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from typer.testing import CliRunner

from fmae_eval.cli import app
from tests.consistency import assert_consistent
from tests.helpers import query_rows
from tests.mcap.helpers import road_frames, write_road_log

runner = CliRunner()



def _rewrite(parquet: Path, edit) -> None:
    table = pq.read_table(parquet)
    pq.write_table(edit(table), parquet)


def _set_first(table: pa.Table, column: str, value: float) -> pa.Table:
    values = table.column(column).to_pylist()
    values[0] = value
    return table.set_column(table.schema.get_field_index(column), column, pa.array(values, table.schema.field(column).type))


def _ingest_av2(folder: Path, db: Path):
    return runner.invoke(app, ["ingest", "av2", str(folder), "--db", str(db), "--workers", "1"])


def test_a_huge_track_position_is_refused_naming_the_file(scenario_copy, tmp_path: Path) -> None:
    scenario_dir, scenario_id = scenario_copy("huge")
    kept_dir, kept_id = scenario_copy("kept")
    parquet = scenario_dir / f"scenario_{scenario_id}.parquet"
    _rewrite(parquet, lambda t: _set_first(t, "position_x", 1e300))
    db = tmp_path / "huge.duckdb"
    result = _ingest_av2(scenario_dir.parent, db)
    assert result.exit_code == 1, result.output
    assert str(parquet) in result.output and "beyond the plausible bound |x|, |y| < 1e7 m" in result.output
    errors = query_rows(db, "select source_uri, scenario_id, stage, error from ingest_errors")
    assert len(errors) == 1 and errors[0][:3] == (str(parquet), scenario_id, "validate")
    assert "position_x 1e+300" in errors[0][3]
    assert query_rows(db, "select count(*) from scenarios") == [(0,)]
    assert query_rows(db, "select count(*) from object_states") == [(0,)]
    assert _ingest_av2(kept_dir.parent, db).exit_code == 0  # a plausible scenario still lands
    assert query_rows(db, "select scenario_id from scenarios") == [(kept_id,)]
    assert_consistent(db)


def test_the_bound_is_strict_and_holds_for_y_too(scenario_copy, tmp_path: Path) -> None:
    scenario_dir, scenario_id = scenario_copy("edge")
    _rewrite(scenario_dir / f"scenario_{scenario_id}.parquet", lambda t: _set_first(t, "position_y", -1e7))
    db = tmp_path / "edge.duckdb"
    result = _ingest_av2(scenario_dir.parent, db)
    assert result.exit_code == 1 and "position_y -10000000.0" in result.output, result.output
    assert_consistent(db)


def test_a_map_coordinate_beyond_the_bound_is_refused(scenario_copy, tmp_path: Path) -> None:
    scenario_dir, scenario_id = scenario_copy("far_map")
    map_path = next(scenario_dir.glob("log_map_archive_*.json"))
    data = json.loads(map_path.read_text())
    lane = next(iter(data["lane_segments"].values()))
    for point in lane["left_lane_boundary"] + lane["right_lane_boundary"]:
        point["x"] += 3e12  # the whole lane far away: a map in the wrong unit or origin
    map_path.write_text(json.dumps(data))
    db = tmp_path / "far.duckdb"
    result = _ingest_av2(scenario_dir.parent, db)
    assert result.exit_code == 1, result.output
    errors = query_rows(db, "select source_uri, stage, error from ingest_errors")
    assert len(errors) == 1 and errors[0][1] == "validate"
    assert f"lane segment {lane['id']}" in errors[0][2] and "beyond the plausible bound" in errors[0][2]
    assert query_rows(db, "select count(*) from lane_segments") == [(0,)]
    assert_consistent(db)


def test_a_huge_position_in_a_drive_log_refuses_its_windows(tmp_path: Path) -> None:
    frames = road_frames(200)
    frames[60].position_y[3] = 1e300  # track 13 at step 60: in the windows from steps 0 and 50
    log = write_road_log(tmp_path / "huge.mcap", frames)
    db = tmp_path / "log.duckdb"
    result = runner.invoke(app, ["ingest", "mcap", str(log), "--db", str(db)])
    assert result.exit_code == 1, result.output
    errors = query_rows(db, "select source_uri, stage, error from ingest_errors order by source_uri")
    assert len(errors) == 2 and all(e[0].startswith(f"{log}#/fmae/objects@") and e[1] == "validate" for e in errors)
    assert all("position_y 1e+300 (track 13" in e[2] for e in errors)
    assert query_rows(db, "select max(abs(position_y)) < 1e7 from object_states") == [(True,)]
    assert query_rows(db, "select count(*) from scenarios") == [(1,)]  # the history-only window of steps 150..199
    assert_consistent(db)


def test_a_huge_position_in_a_ros2_bag_refuses_its_windows(tmp_path: Path) -> None:
    from fmae_eval.synth.ros2 import write_lanelet2
    from tests.mcap.helpers import road_lanes
    from tests.ros2.helpers import lane_dicts, write_frames_bag

    frames = road_frames(200)
    frames[120].position_x[2] = -5e8  # track 12 at step 120: in the window from step 50 only
    bag = write_frames_bag(frames, tmp_path / "huge_bag.mcap")
    osm = tmp_path / "road.osm"
    write_lanelet2(lane_dicts(road_lanes()), osm)
    db = tmp_path / "bag.duckdb"
    result = runner.invoke(app, ["ingest", "ros2", str(bag), "--map", str(osm), "--db", str(db), "--city", "austin"])
    assert result.exit_code == 1, result.output
    errors = query_rows(db, "select source_uri, stage, error from ingest_errors")
    assert len(errors) == 1 and errors[0][0].startswith(f"{bag}#") and errors[0][1] == "validate"
    assert "position_x -500000000.0" in errors[0][2] and "timestep 70" in errors[0][2]
    assert query_rows(db, "select max(abs(position_x)) < 1e7 from object_states") == [(True,)]
    assert_consistent(db)


# -- item 10 of issue 22: one meaning of "the current step" ---------------------------------------


def test_timesteps_1_to_110_are_refused_naming_the_file(scenario_copy, tmp_path: Path) -> None:
    """The same motion numbered 1..110 would be scored one step off (the features' current step is
    index 49, the ground truth's timestep 49): refused with one line, the file named."""
    shifted_dir, shifted_id = scenario_copy("shifted")
    parquet = shifted_dir / f"scenario_{shifted_id}.parquet"
    _rewrite(parquet, lambda t: t.set_column(t.schema.get_field_index("timestep"), "timestep",
                                             pc.add(t.column("timestep"), 1).cast(t.schema.field("timestep").type)))
    db = tmp_path / "shifted.duckdb"
    result = _ingest_av2(shifted_dir.parent, db)
    assert result.exit_code == 1, result.output
    failure_lines = [line for line in result.output.splitlines() if "✗" in line]
    assert len(failure_lines) == 1 and str(parquet) in failure_lines[0] and "timesteps 1..110" in failure_lines[0]
    assert "renumber the scenario's timesteps from 0" in failure_lines[0]
    assert query_rows(db, "select count(*) from scenarios") == [(0,)]
    assert_consistent(db)

    original_dir, original_id = scenario_copy("original")  # the same motion at 0..109 is ingested and scored
    assert _ingest_av2(original_dir.parent, db).exit_code == 0
    assert runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"]).exit_code == 0
    assert query_rows(db, "select scenario_id, fde_m is not null from predictions") == [(original_id, True)]
    assert_consistent(db)


def test_a_step_without_any_row_is_refused(scenario_copy, tmp_path: Path) -> None:
    """A gap (no track at timestep 20) makes index 49 of the sorted timesteps timestep 50."""
    gap_dir, gap_id = scenario_copy("gap")
    parquet = gap_dir / f"scenario_{gap_id}.parquet"
    _rewrite(parquet, lambda t: t.filter(pc.not_equal(t.column("timestep"), 20)))
    db = tmp_path / "gap.duckdb"
    result = _ingest_av2(gap_dir.parent, db)
    assert result.exit_code == 1, result.output
    error = query_rows(db, "select error from ingest_errors")[0][0]
    assert "timesteps 0..109 (109 distinct)" in error and "every timestep from 0 up to the last" in error
    assert_consistent(db)
