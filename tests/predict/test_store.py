"""Writing runs: a run is never replaced by an empty one, whoever writes it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.failures import IngestFailure
from fmae_eval.predict import store
from fmae_eval.tasks import MULTI_AGENT
from tests.metrics.helpers import db_with_ground_truth

runner = CliRunner()
SUBMISSION_COLUMNS = ["scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y"]


def _db(tmp_path: Path, num: int = 3) -> tuple[Path, np.ndarray]:
    return db_with_ground_truth(tmp_path / "runs.duckdb", num)


def _run_rows(db: Path, run: str) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute("select scenario_id, mode from predictions where run = ? order by all", [run]).fetchall()
    finally:
        con.close()


def test_rejected_or_empty_submission_keeps_the_run(tmp_path: Path) -> None:
    db, gts = _db(tmp_path)
    good = tmp_path / "good.parquet"
    ChallengeSubmission({f"sc{i}": (np.ones(1), {f"f{i}": gts[i][None]}) for i in range(3)}).to_parquet(good)
    assert runner.invoke(app, ["import", "submission", str(good), "--db", str(db), "--run", "r"]).exit_code == 0
    before = _run_rows(db, "r")
    assert len(before) == 3

    rejected = tmp_path / "rejected.parquet"  # every scenario fails a check: unknown id, probabilities
    pd.DataFrame([("nowhere", "x", 1.0, np.zeros(60), np.zeros(60)), ("sc0", "f0", 0.3, np.zeros(60), np.zeros(60))],
                 columns=SUBMISSION_COLUMNS).to_parquet(rejected)
    result = runner.invoke(app, ["import", "submission", str(rejected), "--db", str(db), "--run", "r"])
    assert result.exit_code == 1, result.output
    assert "2 scenarios rejected" in result.output and "left as it was" in result.output
    assert _run_rows(db, "r") == before
    con = connect(db, read_only=True)
    assert sorted(r[0] for r in con.execute(
        "select scenario_id from ingest_errors where stage = 'import_submission' and source_uri = ?",
        [str(rejected.resolve())]).fetchall()) == ["nowhere", "sc0"]
    assert con.execute("select num_scenarios from runs where run = 'r'").fetchall() == [(3,)]
    con.close()

    empty = tmp_path / "empty.parquet"
    ChallengeSubmission({}).to_parquet(empty)  # av2's own empty file: no rows, untyped columns
    result = runner.invoke(app, ["import", "submission", str(empty), "--db", str(db), "--run", "r"])
    assert result.exit_code == 1, result.output
    assert "no forecasts" in result.output
    assert _run_rows(db, "r") == before


def test_write_run_never_replaces_a_run_with_an_empty_one(tmp_path: Path) -> None:
    db, gts = _db(tmp_path)
    con = connect(db)
    store.write_run(con, store.RunInfo("cv", "cv"), store.predictions_table(["sc0"], ["f0"], gts[:1, None], np.ones((1, 1))))
    empty = store.predictions_table([], [], np.zeros((0, 1, 60, 2)), np.zeros((0, 1)))
    failure = IngestFailure("model.ckpt", "sc1", "predict", "non-finite forecast")
    with pytest.raises(store.EmptyRunError) as err:
        store.write_run(con, store.RunInfo("cv", "cv"), empty, [failure])
    assert err.value.rejected == (failure,) and err.value.exit_code == 1
    assert con.execute("select scenario_id from predictions where run = 'cv'").fetchall() == [("sc0",)]
    assert con.execute("select num_scenarios from runs where run = 'cv'").fetchall() == [(1,)]
    assert con.execute("select scenario_id, stage from ingest_errors").fetchall() == [("sc1", "predict")]
    con.close()


def test_a_multi_agent_run_lands_in_joint_predictions_and_replaces_a_run_of_that_name(tmp_path: Path) -> None:
    db, gts = _db(tmp_path)
    con = connect(db)
    try:
        single = store.predictions_table([f"sc{i}" for i in range(3)], [f"f{i}" for i in range(3)],
                                         np.stack(gts)[:, None], np.ones((3, 1)))
        store.store_run(con, store.RunInfo(run="r", kind="cv"), single)
        assert con.execute("select task from runs where run = 'r'").fetchall() == [("single-agent",)]

        # two tracks of sc0 in two joint modes: every row of a mode carries that world's probability
        xy = np.zeros((2, 2, 60, 2))
        joint = store.predictions_table(["sc0", "sc0"], ["f0", "other"], xy, np.array([[0.7, 0.3], [0.7, 0.3]]))
        written = store.store_run(con, store.RunInfo(run="r", kind="checkpoint", task=MULTI_AGENT), joint)
        assert written.scenarios == 1
        assert con.execute("select count(*) from predictions where run = 'r'").fetchall() == [(0,)]
        assert con.execute(
            "select track_id, mode, probability from joint_predictions where run = 'r' order by all").fetchall() == [
            ("f0", 0, 0.7), ("f0", 1, 0.3), ("other", 0, 0.7), ("other", 1, 0.3)]
        assert con.execute("select task, num_scenarios, num_modes from runs where run = 'r'").fetchall() == [
            ("multi-agent", 1, 2)]
    finally:
        con.close()
    with pytest.raises(ValueError, match="unknown task"):
        store.RunInfo(run="r", kind="cv", task="three-agent")
