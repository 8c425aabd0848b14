"""AV2 scenario -> a log in the profile (ProfileWriter) -> `fmae ingest mcap --focal <its focal>`: the
same object_states values, the same lane segments within the crop and the same model features as
`fmae ingest av2` of the scenario, on the real scenario and on synthetic ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fmae_eval import api
from fmae_eval.database.db import connect
from fmae_eval.features import extract_batch
from fmae_eval.ingest.logs.windows import MAP_CROP_MARGIN_M
from tests.mcap.helpers import write_av2_log

FLOATS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


def _round_trip(scenario_dir: Path, tmp_path: Path) -> tuple[Path, Path, str, str]:
    """(av2 database, mcap database, av2 scenario id, id of the log's full window)."""
    facts = write_av2_log(scenario_dir, tmp_path / "scenario.mcap")
    av2_db, mcap_db = tmp_path / "av2.duckdb", tmp_path / "mcap.duckdb"
    assert api.ingest([scenario_dir], av2_db, workers=1).ingested == 1
    summary = api.ingest_mcap([tmp_path / "scenario.mcap"], mcap_db, focal=facts["focal"])
    assert summary.failed == 0 and summary.ingested == 2 and summary.inference_only == 1  # full + history-only
    con = connect(mcap_db, read_only=True)
    try:
        window = con.execute("select scenario_id from scenarios where start_timestamp_ns = ? and num_timesteps = 110",
                             [facts["start_ns"]]).fetchall()[0][0]
    finally:
        con.close()
    return av2_db, mcap_db, facts["scenario_id"], window


def _states(db: Path, scenario_id: str) -> dict:
    con = connect(db, read_only=True)
    try:
        rows = con.execute(
            f"select track_id, timestep, observed, object_type, object_category, {', '.join(FLOATS)} "
            "from object_states where scenario_id = ? order by track_id, timestep", [scenario_id]).fetchall()
    finally:
        con.close()
    return {(r[0], r[1]): r[2:] for r in rows}


def _assert_same_states(av2_db: Path, mcap_db: Path, av2_id: str, window_id: str) -> None:
    expected, got = _states(av2_db, av2_id), _states(mcap_db, window_id)
    assert got.keys() == expected.keys()
    for key, want in expected.items():
        have = got[key]
        assert have[:3] == want[:3], key  # observed, object_type, object_category
        np.testing.assert_allclose(have[3:], want[3:], rtol=0, atol=1e-9, err_msg=str(key))


LANE_COLUMNS = ("lane_id", "lane_index", "lane_type", "is_intersection", "left_lane_mark_type", "right_lane_mark_type",
                "left_boundary_x", "left_boundary_y", "left_boundary_z", "right_boundary_x", "right_boundary_y",
                "right_boundary_z", "successors", "predecessors", "left_neighbor_id", "right_neighbor_id",
                "centerline_x", "centerline_y", "centerline_z", "lane_width_m")


def _lanes(db: Path, scenario_id: str, crop_of: str | None = None) -> dict:
    """Lane rows by id; with `crop_of` (a focal track), only those the MCAP crop keeps."""
    within = ""
    if crop_of is not None:
        m = MAP_CROP_MARGIN_M
        within = f"""and least(list_min(left_boundary_x), list_min(right_boundary_x)) <= f.x1 + {m}
            and greatest(list_max(left_boundary_x), list_max(right_boundary_x)) >= f.x0 - {m}
            and least(list_min(left_boundary_y), list_min(right_boundary_y)) <= f.y1 + {m}
            and greatest(list_max(left_boundary_y), list_max(right_boundary_y)) >= f.y0 - {m}"""
    con = connect(db, read_only=True)
    try:
        rows = con.execute(f"""
            with f as (select min(position_x) x0, max(position_x) x1, min(position_y) y0, max(position_y) y1
                       from object_states where scenario_id = $id and track_id = $focal)
            select {', '.join(LANE_COLUMNS)} from lane_segments, f where scenario_id = $id {within}""",
                           {"id": scenario_id, "focal": crop_of or ""}).fetchall()
    finally:
        con.close()
    return {r[0]: r for r in rows}


def _features(db: Path, scenario_id: str):
    con = connect(db, read_only=True)
    try:
        features, failures = extract_batch(con, [scenario_id])
    finally:
        con.close()
    assert not failures
    return features[0]


def _assert_round_trip(scenario_dir: Path, tmp_path: Path) -> None:
    av2_db, mcap_db, av2_id, window_id = _round_trip(scenario_dir, tmp_path)
    _assert_same_states(av2_db, mcap_db, av2_id, window_id)

    av2_features, mcap_features = _features(av2_db, av2_id), _features(mcap_db, window_id)
    focal = av2_features.focal_track_id
    assert mcap_features.focal_track_id == focal
    expected_lanes, got_lanes = _lanes(av2_db, av2_id, crop_of=focal), _lanes(mcap_db, window_id)
    assert got_lanes == expected_lanes
    assert mcap_features.track_ids == av2_features.track_ids
    assert mcap_features.city == av2_features.city
    assert mcap_features.origin_xy == av2_features.origin_xy and mcap_features.theta == av2_features.theta
    assert mcap_features.arrays.keys() == av2_features.arrays.keys()
    for name, expected in av2_features.arrays.items():
        np.testing.assert_array_equal(mcap_features.arrays[name], expected, err_msg=name)


def test_real_scenario_round_trips(real_scenario_dir: Path, tmp_path: Path) -> None:
    _assert_round_trip(real_scenario_dir, tmp_path)


@pytest.mark.parametrize("index", [0, 3, 5])
def test_synthetic_scenarios_round_trip(synth_dataset: Path, tmp_path: Path, index: int) -> None:
    scenario_dir = sorted((synth_dataset / "train").iterdir())[index]
    _assert_round_trip(scenario_dir, tmp_path)
