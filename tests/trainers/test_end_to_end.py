"""synth -> ingest -> features build -> train, with the real feature cache."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.features.constants import FEATURE_VERSION
from tests.trainers.conftest import NUM_TRAIN, NUM_VAL, ingest
from tests.trainers.helpers import rows

runner = CliRunner()
TINY = ["--size", "tiny", "--epochs", "1", "--batch-size", "4", "--warmup-epochs", "0"]


def test_synthetic_scenarios_train_end_to_end(feature_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "runs" / "e2e"
    out.parent.mkdir()
    result = runner.invoke(app, ["train", "scratch", "--db", str(feature_db), "--out", str(out), *TINY])
    assert result.exit_code == 0, result.output
    assert rows(feature_db, "select status, num_train_scenarios, num_val_scenarios, feature_version "
                            "from train_runs") == [("finished", NUM_TRAIN, NUM_VAL, str(FEATURE_VERSION))]
    assert rows(feature_db, "select count(*) from train_epochs where minFDE6 > 0") == [(1,)]


def test_a_database_without_features_is_one_clear_error(synth_root: Path, tmp_path: Path) -> None:
    db = ingest(synth_root, tmp_path / "fmae.duckdb", features=False)
    out = tmp_path / "nofeat"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), *TINY])
    assert result.exit_code == 2
    assert "no current features" in result.output and "fmae features build" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not out.exists() and not (tmp_path / ".nofeat.partial").exists()
    assert rows(db, "select count(*) from train_runs") == [(0,)]


def test_trained_checkpoint_forecasts_and_sql_metrics_agree(feature_db: Path, tmp_path: Path) -> None:
    """A trained checkpoint's forecasts, scored in SQL, match av2's functions and the trainer's own numbers."""
    import numpy as np
    import pytest
    from av2.datasets.motion_forecasting.eval.metrics import (
        compute_ade,
        compute_brier_fde,
        compute_fde,
        compute_is_missed_prediction,
    )

    from fmae_eval.db import connect
    from fmae_eval.metrics import compute_metrics

    out = tmp_path / "runs" / "scored"
    train = runner.invoke(app, ["train", "scratch", "--db", str(feature_db), "--out", str(out), *TINY])
    assert train.exit_code == 0, train.output
    predict = runner.invoke(app, ["predict", "--db", str(feature_db), "--checkpoint", str(out / "best.ckpt"),
                                  "--run", "trained", "--split", "val"])
    assert predict.exit_code == 0, predict.output
    con = connect(feature_db, read_only=True)
    per_scenario = {r[0]: r[1:] for r in con.execute(
        "select scenario_id, minADE1, minFDE1, MR1, minADE6, minFDE6, MR6, brier_minFDE6 from scenario_metrics "
        "where run = 'trained'").fetchall()}
    assert len(per_scenario) == NUM_VAL
    for scenario_id, got in per_scenario.items():
        rows_ = con.execute("select probability, x, y from predictions where run = 'trained' and scenario_id = ? "
                            "order by mode", [scenario_id]).fetchall()
        probabilities = np.array([r[0] for r in rows_])
        forecasts = np.stack([np.stack([np.array(r[1]), np.array(r[2])], axis=-1) for r in rows_])
        gx, gy = con.execute("select x, y from focal_ground_truth where scenario_id = ?", [scenario_id]).fetchall()[0]
        gt = np.stack([np.array(gx), np.array(gy)], axis=-1)
        ade, fde = compute_ade(forecasts, gt), compute_fde(forecasts, gt)
        missed = compute_is_missed_prediction(forecasts, gt)
        brier = compute_brier_fde(forecasts, gt, probabilities)
        top, best = int(np.argmax(probabilities)), int(np.argmin(fde))
        expected = (ade[top], fde[top], float(missed[top]), ade[best], fde[best], float(missed[best]), brier[best])
        assert got == pytest.approx(expected, abs=1e-6)
    logged = con.execute("select minFDE6, minADE6 from train_epochs order by minFDE6 limit 1").fetchall()[0]
    overall = compute_metrics(con, ["trained"]).to_pylist()[0]
    # the trainer scores in float32 in the local frame, SQL in float64 in the world frame
    assert overall["minFDE6"] == pytest.approx(logged[0], abs=1e-3)
    assert overall["minADE6"] == pytest.approx(logged[1], abs=1e-3)
