"""Import and export of av2 challenge submissions, checked with av2's own ChallengeSubmission."""

from __future__ import annotations

from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pytest
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.metrics import compute_metrics
from tests.metrics.helpers import db_with_ground_truth

runner = CliRunner()


def _db_with_truth(tmp_path: Path, num: int = 5) -> tuple[Path, np.ndarray]:
    return db_with_ground_truth(tmp_path / "s.duckdb", num)


def test_round_trip_through_av2(tmp_path: Path) -> None:
    db, gts = _db_with_truth(tmp_path)
    rng = np.random.default_rng(1)
    predictions = {}
    for i in range(5):
        probabilities = rng.dirichlet(np.ones(6))
        predictions[f"sc{i}"] = (probabilities, {f"f{i}": gts[i][None] + rng.normal(size=(6, 60, 2))})
    source = tmp_path / "in.parquet"
    ChallengeSubmission(predictions).to_parquet(source)
    result = runner.invoke(app, ["import", "submission", str(source), "--db", str(db), "--run", "imported"])
    assert result.exit_code == 0, result.output
    out = tmp_path / "out.parquet"
    result = runner.invoke(app, ["export", "submission", "--db", str(db), "--run", "imported", "--out", str(out)])
    assert result.exit_code == 0, result.output
    back = ChallengeSubmission.from_parquet(out)
    assert set(back.predictions) == set(predictions)
    for scenario_id, (probabilities, tracks) in predictions.items():
        got_probabilities, got_tracks = back.predictions[scenario_id]
        order = np.argsort(-probabilities, kind="stable")  # from_parquet sorts by probability
        np.testing.assert_allclose(np.sort(got_probabilities)[::-1], probabilities[order])
        (track_id, trajectories), = tracks.items()
        np.testing.assert_allclose(np.sort(got_tracks[track_id].reshape(6, -1), axis=0),
                                   np.sort(trajectories.reshape(6, -1), axis=0))
    con = connect(db, read_only=True)
    assert compute_metrics(con, ["imported"]).to_pylist()[0]["count"] == 5


def test_bad_scenarios_are_reported_one_by_one(tmp_path: Path) -> None:
    db, gts = _db_with_truth(tmp_path)
    rows = []

    def add(scenario_id, track_id, probabilities, length=60, shift=0.0):
        for p in probabilities:
            rows.append((scenario_id, track_id, p, np.full(length, shift), np.zeros(length)))

    add("sc0", "f0", [0.5, 0.5])  # fine
    add("sc1", "f1", [0.5, 0.4])  # sums to 0.9
    add("sc2", "f2", [1.0], length=59)  # wrong shape
    add("nowhere", "x", [1.0])  # unknown scenario
    add("sc3", "not_focal", [1.0])  # not the focal track
    add("sc4", "f4", [1 / 7] * 7)  # too many modes
    path = tmp_path / "bad.parquet"
    pd.DataFrame(rows, columns=["scenario_id", "track_id", "probability", "predicted_trajectory_x",
                                "predicted_trajectory_y"]).to_parquet(path)
    result = runner.invoke(app, ["import", "submission", str(path), "--db", str(db), "--run", "bad"])
    assert result.exit_code == 1
    assert "5 scenarios rejected" in result.output
    con = connect(db, read_only=True)
    recorded = dict(con.execute(
        "select scenario_id, error from ingest_errors where stage = 'import_submission'").fetchall())
    assert set(recorded) == {"sc1", "sc2", "nowhere", "sc3", "sc4"}
    assert "sum to 0.9" in recorded["sc1"] and "59..59 steps" in recorded["sc2"]
    assert "unknown scenario" in recorded["nowhere"] and "focal track f3" in recorded["sc3"]
    assert "at most 6" in recorded["sc4"]
    assert con.execute("select scenario_id, count(*) from predictions where run = 'bad' group by all").fetchall() == [("sc0", 2)]


def test_missing_columns_and_unreadable_file(tmp_path: Path) -> None:
    db, _ = _db_with_truth(tmp_path)
    path = tmp_path / "cols.parquet"
    pd.DataFrame({"scenario_id": ["sc0"], "probability": [1.0]}).to_parquet(path)
    result = runner.invoke(app, ["import", "submission", str(path), "--db", str(db), "--run", "x"])
    assert result.exit_code == 2 and "missing columns track_id" in result.output
    junk = tmp_path / "junk.parquet"
    junk.write_text("nope")
    result = runner.invoke(app, ["import", "submission", str(junk), "--db", str(db), "--run", "x"])
    assert result.exit_code == 2 and "not a readable parquet file" in result.output
    con = connect(db, read_only=True)
    assert con.execute("select count(*) from runs").fetchall() == [(0,)]
    absent = tmp_path / "absent.duckdb"
    result = runner.invoke(app, ["import", "submission", str(path), "--db", str(absent), "--run", "x"])
    assert result.exit_code == 2 and "no such database" in result.output and not absent.exists()


def test_rerun_replaces_atomically(tmp_path: Path, monkeypatch) -> None:
    """A run that fails while writing leaves the previous run of that name untouched."""
    from fmae_eval.predict import store

    db, gts = _db_with_truth(tmp_path)
    con = connect(db)
    rows = store.predictions_table(["sc0"], ["f0"], gts[:1, None], np.ones((1, 1)))
    store.write_run(con, store.RunInfo("r", "cv"), rows)
    broken = store.predictions_table(["sc1"], ["f1"], gts[1:2, None], np.ones((1, 1)))
    monkeypatch.setattr(store.sql, "internal", lambda name: "select * from no_such_relation")
    with pytest.raises(duckdb.Error):
        store.write_run(con, store.RunInfo("r", "cv"), broken)
    assert con.execute("select scenario_id from predictions where run = 'r'").fetchall() == [("sc0",)]
    assert con.execute("select count(*) from runs").fetchall() == [(1,)]


def test_nulls_are_rejected_per_scenario_before_anything_is_written(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    db, _ = _db_with_truth(tmp_path)
    line = [0.0] * 60
    holed = line[:30] + [None] + line[31:]
    rows = [  # (scenario_id, track_id, probability, x, y)
        ("sc0", "f0", 0.5, line, line), ("sc0", "f0", 0.5, line, line),  # fine
        ("sc1", "f1", 0.5, line, line), ("sc1", "f1", 0.5, holed, line),  # a NULL point
        ("sc2", "f2", 1.0, line, line), ("sc2", "f2", None, line, line),  # a NULL probability
        ("sc3", "f3", 0.5, line, line), ("sc3", None, 0.5, line, line),  # a NULL track id
        ("sc4", "f4", 1.0, None, line),  # a NULL trajectory
        (None, "f0", 1.0, line, line), (None, "f1", 1.0, line, line),  # rows 9 and 10: no scenario id
    ]
    columns = list(zip(*rows))
    path = tmp_path / "nulls.parquet"
    pq.write_table(pa.table({
        "scenario_id": pa.array(columns[0], pa.string()), "track_id": pa.array(columns[1], pa.string()),
        "probability": pa.array(columns[2], pa.float64()),
        "predicted_trajectory_x": pa.array(columns[3], pa.list_(pa.float64())),
        "predicted_trajectory_y": pa.array(columns[4], pa.list_(pa.float64())),
    }), path)
    result = runner.invoke(app, ["import", "submission", str(path), "--db", str(db), "--run", "nulls"])
    assert result.exit_code == 1, result.output
    assert "5 scenarios rejected" in result.output and "(no scenario id)" in result.output
    con = connect(db, read_only=True)
    recorded = {r[0]: r[1] for r in con.execute(
        "select scenario_id, error from ingest_errors where stage = 'import_submission'").fetchall()}
    assert set(recorded) == {"sc1", "sc2", "sc3", "sc4", None}
    assert "NULL points" in recorded["sc1"] and "NULL probability" in recorded["sc2"]
    assert "NULL track_id" in recorded["sc3"] and "NULL predicted_trajectory" in recorded["sc4"]
    assert "NULL scenario_id in rows 9, 10" in recorded[None]
    assert con.execute("select scenario_id, count(*) from predictions where run = 'nulls' group by all").fetchall() == [("sc0", 2)]
    assert con.execute("select num_scenarios from runs where run = 'nulls'").fetchall() == [(1,)]
