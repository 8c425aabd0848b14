"""`fmae import ros2-predictions`: PredictedObjects recorded in the bag become a run scored like any model's;
paths shorter than 6 s are a recorded per-scenario rejection."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.sources.ros2 import msgs
from fmae_eval.synth.ros2 import predicted_objects, track_uuid
from tests.consistency import assert_consistent
from tests.ros2.helpers import (
    STEP_NS,
    scenario_rows,
    write_scenario_bag,
    write_scenario_map,
)

runner = CliRunner()


def _rows(db: Path, sql: str, params=()) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql, list(params)).fetchall()
    finally:
        con.close()


def _focal_state(rows: list[dict], step: int) -> tuple[float, float, float, float]:
    focal = rows[0]["focal_track_id"]
    row = next(r for r in rows if r["track_id"] == focal and r["timestep"] == step)
    return row["position_x"], row["position_y"], row["velocity_x"], row["velocity_y"]


def test_recorded_predictions_become_a_run(real_scenario_dir: Path, tmp_path: Path) -> None:
    rows = scenario_rows(real_scenario_dir)
    start, focal = int(rows[0]["start_timestamp"]), rows[0]["focal_track_id"]
    store = msgs.typestore()
    x, y, vx, vy = _focal_state(rows, 49)
    constant = [(x + vx * k * 0.5, y + vy * k * 0.5) for k in range(21)]  # 10 s at 0.5 s: constant velocity
    turned = [(x + vy * k * 0.25, y - vx * k * 0.25) for k in range(41)]  # 10 s at 0.25 s, another heading
    short = [(x + vx * k * 0.5, y + vy * k * 0.5) for k in range(7)]  # 3 s: left out
    other = track_uuid("some-other-track")
    at_49 = predicted_objects(store, start + 49 * STEP_NS, [
        (other, [(1.0, 0.5, constant)]),
        (track_uuid(focal), [(0.2, 0.25, turned), (0.6, 0.5, constant), (0.9, 0.5, short)]),
    ])
    hx, hy, _, _ = _focal_state(rows, 109)
    at_109 = predicted_objects(store, start + 109 * STEP_NS, [  # the history-only window: only short paths
        (track_uuid(focal), [(1.0, 0.5, [(hx + k, hy) for k in range(9)])])])
    bag = tmp_path / "stack_bag"
    facts = write_scenario_bag(real_scenario_dir, bag, predictions={49: at_49, 109: at_109})
    osm = write_scenario_map(real_scenario_dir, tmp_path / "lanelet2_map.osm")
    db = tmp_path / "stack.duckdb"
    assert api.ingest_ros2([bag], db, map_path=osm, focal=facts["focal_uuid"]).ingested == 2

    result = runner.invoke(app, ["import", "ros2-predictions", str(bag), "--db", str(db), "--run", "autoware"])
    assert result.exit_code == 1, result.output  # one window rejected
    assert "1 of 2 windows imported" in result.output
    modes = _rows(db, "select mode, probability, x, y from predictions where run = 'autoware' order by mode")
    assert [m[0] for m in modes] == [0, 1]
    high, low = float(np.float32(0.6)), float(np.float32(0.2))  # confidence is a float32 field
    np.testing.assert_allclose([m[1] for m in modes], [high / (high + low), low / (high + low)], rtol=0, atol=1e-12)
    t = np.arange(1, 61) / 10
    np.testing.assert_allclose(modes[0][2], x + vx * t, atol=1e-6)
    np.testing.assert_allclose(modes[1][3], y - vx * t, atol=1e-6)
    errors = _rows(db, "select scenario_id, stage, error from ingest_errors where stage = 'import_ros2_predictions'")
    history = _rows(db, "select scenario_id from scenarios where num_timesteps = 50")[0][0]
    assert len(errors) == 1 and errors[0][0] == history
    assert "end at most 4.00 s" in errors[0][2] and "not padded" in errors[0][2]

    api.predict(db, "cv", cv=True)
    metrics = runner.invoke(app, ["metrics", "--db", str(db), "--run", "autoware", "--run", "cv", "--format", "json"])
    assert metrics.exit_code == 0, metrics.output
    import json

    by_run = {r["run"]: r for r in json.loads(metrics.stdout)}
    # the most confident path is constant velocity: its minADE1 is the cv baseline's
    assert math.isclose(by_run["autoware"]["minADE1"], by_run["cv"]["minADE1"], abs_tol=1e-6)
    assert by_run["autoware"]["count"] == by_run["cv"]["count"] == 1
    assert_consistent(db)


def test_bag_not_ingested(real_scenario_dir: Path, tmp_path: Path) -> None:
    bag = tmp_path / "other.mcap"
    write_scenario_bag(real_scenario_dir, bag)
    db = tmp_path / "empty.duckdb"
    api.ingest([real_scenario_dir], db, workers=1)
    result = runner.invoke(app, ["import", "ros2-predictions", str(bag), "--db", str(db), "--run", "autoware"])
    assert result.exit_code == 2 and "ingest it first" in result.output, result.output
