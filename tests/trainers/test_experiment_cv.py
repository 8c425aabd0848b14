"""The experiment's constant-velocity row is `fmae predict --model cv`'s baseline, scored like the forecasters."""

from __future__ import annotations

from pathlib import Path

import pytest
from rich.console import Console

from fmae_eval.database.db import connect
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.experiments.pretrain_vs_scratch import ExperimentConfig, pretrain_vs_scratch
from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS, compute_metrics
from fmae_eval.models import sizes
from fmae_eval.predict.store import RunInfo, cv_predictions, write_run
from tests.trainers.helpers import NUM_VAL
from trainers.config import Recipe


def test_the_experiments_cv_row_equals_scoring_cv_predictions(feature_db: Path, tmp_path: Path) -> None:
    recipe = Recipe(epochs=1, batch_size=4, warmup_epochs=0)
    config = ExperimentConfig(db=feature_db, out=tmp_path / "exp", train=ScenarioSelection(split="train"),
                              val=ScenarioSelection(split="val"), size="tiny", pretrain=recipe, finetune=recipe,
                              scratch=recipe, drop_path=sizes.PAPER_DROP_PATH)
    results = pretrain_vs_scratch(config, console=Console(quiet=True))
    cv_row = results["rows"][0]
    assert cv_row["method"] == "constant velocity"

    con = connect(feature_db)
    try:
        val_ids = [r[0] for r in con.execute("select scenario_id from scenarios where split = 'val'").fetchall()]
        assert write_run(con, RunInfo("cv", "cv"), cv_predictions(con, val_ids)) == NUM_VAL
        scored = compute_metrics(con, ["cv"]).to_pylist()[0]
    finally:
        con.close()
    # the experiment scores in float32 in each scenario's local frame, SQL in float64 in the world frame
    for metric in DISPLACEMENT_METRIC_COLUMNS:
        assert cv_row[metric] == pytest.approx(scored[metric], abs=1e-5), metric
