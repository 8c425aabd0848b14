"""The real AV2 scenario as an Autoware bag (rosbag2 folder, MCAP) + a Lanelet2 map of its lanes ->
`fmae ingest ros2`: AV2 ingest's object states (ids through the UUID rule, types where the table
keeps them), the same lane segments and successors, the same constant-velocity metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fmae_eval import api
from fmae_eval.database.db import connect
from fmae_eval.ingest.logs.windows import MAP_CROP_MARGIN_M
from fmae_eval.sources.ros2.decoders import LABELS
from fmae_eval.synth.ros2 import track_uuid
from tests.ros2.helpers import write_scenario_bag, write_scenario_map

FLOATS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


def _ids(db: Path, sql: str, params=()) -> list:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql, list(params)).fetchall()
    finally:
        con.close()


def _states(db: Path, scenario_id: str) -> dict:
    rows = _ids(db, f"select track_id, timestep, object_type, {', '.join(FLOATS)} from object_states "
                    "where scenario_id = ?", [scenario_id])
    return {(r[0], r[1]): r[2:] for r in rows}


def ingest_pair(scenario_dir: Path, tmp_path: Path, bag: Path, rewrite=None,
                **bag_options) -> tuple[Path, Path, str, str, dict]:
    """AV2 ingest of the scenario and `fmae ingest ros2` of it written as a bag (`rewrite`: bag -> the bag
    to ingest instead, made from it)."""
    facts = write_scenario_bag(scenario_dir, bag, **bag_options)
    if rewrite is not None:
        bag = rewrite(bag)
    osm = write_scenario_map(scenario_dir, tmp_path / "lanelet2_map.osm")
    av2_db, ros_db = tmp_path / "av2.duckdb", tmp_path / "ros2.duckdb"
    assert api.ingest([scenario_dir], av2_db, workers=1).ingested == 1
    summary = api.ingest_ros2([bag], ros_db, map_path=osm, focal=facts["focal_uuid"], city=facts["city"])
    assert summary.failed == 0, summary.failures
    assert summary.ingested == 2 and summary.inference_only == 1  # the full window + the history-only one
    window = _ids(ros_db, "select scenario_id from scenarios where start_timestamp_ns = ? and num_timesteps = 110",
                  [facts["start_ns"]])[0][0]
    return av2_db, ros_db, facts["scenario_id"], window, facts


def assert_same_states(av2_db: Path, ros_db: Path, av2_id: str, window: str) -> None:
    expected, got = _states(av2_db, av2_id), _states(ros_db, window)
    ids = {track: "AV" if track == "AV" else str(track_uuid(track)) for track, _ in expected}
    assert got.keys() == {(ids[t], step) for t, step in expected}
    for (track, step), want in expected.items():
        have = got[(ids[track], step)]
        kept = want[0] if want[0] in LABELS else "unknown"
        assert have[0] == kept, (track, step)
        np.testing.assert_allclose(have[1:], want[1:], rtol=0, atol=1e-6, err_msg=f"{track} {step}")


def test_real_scenario_round_trips(real_scenario_dir: Path, tmp_path: Path) -> None:
    av2_db, ros_db, av2_id, window, facts = ingest_pair(real_scenario_dir, tmp_path, tmp_path / "drive_bag")
    assert_same_states(av2_db, ros_db, av2_id, window)
    scenario = _ids(ros_db, "select source, focal_track_id, city, map_uri from scenarios where scenario_id = ?",
                    [window])[0]
    assert scenario[:3] == ("ros2", facts["focal_uuid"], facts["city"]) and scenario[3].endswith("lanelet2_map.osm")

    m = MAP_CROP_MARGIN_M
    crop = f"""with f as (select min(position_x) x0, max(position_x) x1, min(position_y) y0, max(position_y) y1
                   from object_states where scenario_id = $id and track_id = $focal)
        select lane_id, successors, predecessors, lane_type, is_intersection, left_lane_mark_type,
               right_lane_mark_type, centerline_x, centerline_y, lane_width_m from lane_segments, f
        where scenario_id = $id
          and least(list_min(left_boundary_x), list_min(right_boundary_x)) <= f.x1 + {m}
          and greatest(list_max(left_boundary_x), list_max(right_boundary_x)) >= f.x0 - {m}
          and least(list_min(left_boundary_y), list_min(right_boundary_y)) <= f.y1 + {m}
          and greatest(list_max(left_boundary_y), list_max(right_boundary_y)) >= f.y0 - {m}"""
    con = connect(av2_db, read_only=True)
    try:
        expected = {r[0]: r for r in con.execute(crop, {"id": av2_id, "focal": facts["focal"]}).fetchall()}
        in_map = {r[0] for r in con.execute("select lane_id from lane_segments where scenario_id = ?", [av2_id]).fetchall()}
    finally:
        con.close()
    got = {r[0]: r for r in _ids(ros_db, "select lane_id, successors, predecessors, lane_type, is_intersection, "
                                 "left_lane_mark_type, right_lane_mark_type, centerline_x, centerline_y, lane_width_m "
                                 "from lane_segments where scenario_id = ?", [window])}
    assert len(got) == len(expected) and got.keys() == expected.keys()
    for lane_id, want in expected.items():
        have = got[lane_id]
        # a Lanelet2 map holds only its own lanelets: AV2's references to lanes beyond the archive cannot be there
        assert sorted(have[1]) == sorted(s for s in want[1] if s in in_map), lane_id
        assert sorted(have[2]) == sorted(p for p in want[2] if p in in_map), lane_id
        assert have[3:7] == want[3:7], lane_id
        for a, b in zip(have[7:], want[7:]):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)

    for db in (av2_db, ros_db):
        api.predict(db, "cv", cv=True)
    cv_av2 = api.open(av2_db).metrics("cv").drop("source", strict=False)
    cv_ros = api.open(ros_db).metrics("cv").drop("source", strict=False)
    assert cv_ros.columns == cv_av2.columns
    for column in cv_av2.columns:
        a, b = cv_av2[column].to_list(), cv_ros[column].to_list()
        if isinstance(a[0], float):
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-6, err_msg=column)
        else:
            assert b == a, column
