"""The real AV2 scenario of ../shared/data ingests to exactly the counts of its README."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from tests.helpers import REAL_SCENARIO_ID


def test_real_scenario_counts(real_scenario_dir: Path, tmp_path: Path) -> None:
    db = tmp_path / "real.duckdb"
    result = CliRunner().invoke(app, ["ingest", "av2", str(real_scenario_dir), "--db", str(db), "--split", "val"])
    assert result.exit_code == 0, result.output
    con = connect(db, read_only=True)
    assert con.execute("select count(*) from object_states").fetchall()[0][0] == 2434
    assert con.execute("select count(distinct track_id) from object_states").fetchall()[0][0] == 58
    assert con.execute("select count(distinct timestep) from object_states").fetchall()[0][0] == 110
    assert con.execute("select count(*) from lane_segments").fetchall()[0][0] == 71
    row = con.sql(
        "select scenario_id, split, city, focal_track_id, source, num_timesteps, num_tracks, num_lane_segments "
        "from scenarios"
    ).fetchall()
    assert row == [(REAL_SCENARIO_ID, "val", "austin", "138951", "av2", 110, 58, 71)]


def test_real_scenario_matches_av2_api(real_scenario_dir: Path, tmp_path: Path) -> None:
    """Rows equal the av2 loaders' view: tracks, states, and compute_midpoint_line's centerlines."""
    db = tmp_path / "real.duckdb"
    assert CliRunner().invoke(app, ["ingest", "av2", str(real_scenario_dir), "--db", str(db)]).exit_code == 0
    con = connect(db, read_only=True)
    scenario = load_argoverse_scenario_parquet(real_scenario_dir / f"scenario_{REAL_SCENARIO_ID}.parquet")
    states = con.sql(
        "select track_id, timestep, position_x, position_y, heading, velocity_x, velocity_y "
        "from object_states order by row_index"
    ).fetchall()
    expected = [
        (t.track_id, s.timestep, *s.position, s.heading, *s.velocity) for t in scenario.tracks for s in t.object_states
    ]
    assert len(states) == len(expected)
    got = {(r[0], r[1]): r[2:] for r in states}
    for track_id, step, *values in expected:
        np.testing.assert_allclose(got[(track_id, step)], values, rtol=0, atol=1e-9)

    static_map = ArgoverseStaticMap.from_json(real_scenario_dir / f"log_map_archive_{REAL_SCENARIO_ID}.json")
    lanes = con.sql(
        "select lane_id, lane_type, is_intersection, centerline_x, centerline_y, centerline_z, lane_width_m, "
        "successors, predecessors from lane_segments order by lane_index"
    ).fetchall()
    assert [r[0] for r in lanes] == list(static_map.vector_lane_segments)
    for lane_id, lane_type, is_intersection, cx, cy, cz, width, successors, predecessors in lanes:
        segment = static_map.vector_lane_segments[lane_id]
        centerline, ref_width = compute_midpoint_line(
            segment.left_lane_boundary.xyz, segment.right_lane_boundary.xyz, num_interp_pts=20
        )
        np.testing.assert_allclose(np.stack([cx, cy, cz], axis=1), centerline, rtol=0, atol=1e-9)
        assert abs(width - ref_width) < 1e-9
        assert lane_type == segment.lane_type.value
        assert is_intersection == segment.is_intersection
        assert successors == segment.successors
        assert predecessors == segment.predecessors
