"""AV2 scenario -> `fmae ingest av2` -> `fmae export mcap` -> `fmae ingest mcap`: the same object_states rows
(values to 1e-9), the same lane segments (within the ingest's map crop) and the same model features for
the scenario's window, on the real scenario and on synthetic ones, alone and several in one log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.exports.mcap import SCENARIO_METADATA
from tests.mcap.helpers import read_log
from tests.mcap.test_round_trip import (
    LANE_COLUMNS,
    _assert_same_states,
    _features,
    _lanes,
)

runner = CliRunner()


def _window_of(mcap_db: Path, start_ns: int) -> str:
    con = connect(mcap_db, read_only=True)
    try:
        (row,) = con.execute("select scenario_id from scenarios where start_timestamp_ns = ? and num_timesteps = 110",
                             [start_ns]).fetchall()
    finally:
        con.close()
    return row[0]


def _assert_same_scenario(av2_db: Path, mcap_db: Path, av2_id: str, window_id: str) -> None:
    _assert_same_states(av2_db, mcap_db, av2_id, window_id)
    av2_features, mcap_features = _features(av2_db, av2_id), _features(mcap_db, window_id)
    focal = av2_features.focal_track_id
    assert mcap_features.focal_track_id == focal
    _assert_same_lanes(_lanes(mcap_db, window_id), _lanes(av2_db, av2_id, crop_of=focal))
    assert mcap_features.track_ids == av2_features.track_ids and mcap_features.city == av2_features.city
    assert mcap_features.origin_xy == av2_features.origin_xy and mcap_features.theta == av2_features.theta
    assert mcap_features.arrays.keys() == av2_features.arrays.keys()
    for name, expected in av2_features.arrays.items():
        assert (mcap_features.arrays[name] == expected).all(), name


def _assert_same_lanes(got: dict, expected: dict) -> None:
    """The map's own fields equal; the centerline and width that ingest computes equal to 1e-9 (they are
    computed vectorised over a batch of maps, and another batch can change their last bits)."""
    assert got.keys() == expected.keys()
    computed = [LANE_COLUMNS.index(c) for c in ("centerline_x", "centerline_y", "centerline_z", "lane_width_m")]
    for lane_id, want in expected.items():
        have = got[lane_id]
        assert [v for i, v in enumerate(have) if i not in computed] == \
               [v for i, v in enumerate(want) if i not in computed], lane_id
        for i in computed:
            np.testing.assert_allclose(have[i], want[i], rtol=0, atol=1e-9, err_msg=f"{lane_id} {LANE_COLUMNS[i]}")


def _export(av2_db: Path, out: Path, ids: list[str]) -> dict[str, dict[str, str]]:
    args = ["export", "mcap", "--db", str(av2_db), "--out", str(out)]
    for scenario_id in ids:
        args += ["--scenario", scenario_id]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return {meta["scenario_id"]: meta for name, meta in read_log(out).metadata if name == SCENARIO_METADATA}


def _round_trip(scenario_dirs: list[Path], tmp_path: Path) -> None:
    av2_db = tmp_path / "av2.duckdb"
    assert api.ingest(scenario_dirs, av2_db, workers=1).ingested == len(scenario_dirs)
    con = connect(av2_db)
    try:  # one log is in one city (synth draws cities at random); the city is data the round trip carries
        con.execute("update scenarios set city = (select min(city) from scenarios)")
    finally:
        con.close()
    ids = [d.name for d in scenario_dirs]
    placed = _export(av2_db, tmp_path / "log.mcap", ids)
    assert list(placed) == ids
    for i, scenario_id in enumerate(ids):
        # one ingest per scenario, forcing its focal track (the auto rule may choose another vehicle)
        mcap_db = tmp_path / f"mcap{i}.duckdb"
        summary = api.ingest_mcap([tmp_path / "log.mcap"], mcap_db, focal=placed[scenario_id]["focal_track_id"])
        assert summary.failed == 0
        _assert_same_scenario(av2_db, mcap_db, scenario_id, _window_of(mcap_db, int(placed[scenario_id]["log_time_ns"])))


def test_the_real_scenario_round_trips_through_export(real_scenario_dir: Path, tmp_path: Path) -> None:
    _round_trip([real_scenario_dir], tmp_path)


@pytest.mark.parametrize("index", [0, 3, 5])
def test_a_synthetic_scenario_round_trips_through_export(synth_dataset: Path, tmp_path: Path, index: int) -> None:
    _round_trip([sorted((synth_dataset / "train").iterdir())[index]], tmp_path)


def test_scenarios_exported_into_one_log_round_trip_each(synth_dataset: Path, real_scenario_dir: Path,
                                                         tmp_path: Path) -> None:
    train = sorted((synth_dataset / "train").iterdir())
    _round_trip([train[1], real_scenario_dir, train[4]], tmp_path)
