"""Non-finite numbers never reach a run: refused in checkpoints, per scenario in predict and at every write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.features import FEATURE_VERSION
from fmae_eval.metrics import compute_metrics
from fmae_eval.models import (
    CheckpointError,
    ForecastModel,
    load_model,
    load_pretrained_encoder,
    save_checkpoint,
)
from fmae_eval.models.kinds import forecast as forecast_kind
from fmae_eval.predict import store
from tests.metrics.helpers import add_scenario
from tests.models.helpers import TINY_FORECAST, random_state_dict

runner = CliRunner()


@pytest.fixture
def ingested(synth_dataset: Path, tmp_path: Path) -> Path:
    db = tmp_path / "p.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db)]).exit_code == 0
    return db


def _tiny_checkpoint(path: Path, edit=None) -> Path:
    torch.manual_seed(0)
    model = ForecastModel(TINY_FORECAST)
    if edit is not None:
        with torch.no_grad():
            edit(model)
    return save_checkpoint(path, model, "forecast", TINY_FORECAST, FEATURE_VERSION)


def test_non_finite_weights_are_refused_naming_tensor_and_file(ingested: Path, tmp_path: Path) -> None:
    path = _tiny_checkpoint(tmp_path / "nan.ckpt", lambda m: m.decoder.pi[0].weight.view(-1)[3].fill_(float("nan")))
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    assert str(path) in str(err.value) and "decoder.pi.0.weight" in str(err.value)
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(path), "--run", "nan"])
    assert result.exit_code == 2, result.output
    assert "decoder.pi.0.weight holds 1 non-finite value" in result.output
    assert len(result.output.strip().splitlines()) == 1
    con = connect(ingested, read_only=True)
    assert con.execute("select count(*) from runs").fetchall() == [(0,)]
    con.close()
    state = random_state_dict("pretrain")
    state["blocks.0.attn.in_proj_weight"][0, 0] = float("inf")  # fine-tuning's way in
    with pytest.raises(CheckpointError, match="blocks.0.attn.in_proj_weight holds 1 non-finite"):
        load_pretrained_encoder(ForecastModel(), state)


def test_predict_leaves_out_scenarios_with_non_finite_forecasts(ingested: Path, tmp_path: Path, monkeypatch) -> None:
    path = _tiny_checkpoint(tmp_path / "tiny.ckpt")
    real = forecast_kind.fast_forecaster  # what the forecast kind's forecaster predicts with
    calls = []

    def poisoning(model):
        forecaster = real(model)

        class Poisoned:
            def forecast_focal(self, batch):
                out = forecaster.forecast_focal(batch)
                if not calls:  # the first batch: a NaN position in scenario 0, an infinite logit in scenario 1
                    out["y_hat"][0, 2, 10, 1] = float("nan")
                    out["pi"][1, 4] = float("inf")
                calls.append(1)
                return out

        return Poisoned()

    monkeypatch.setattr(forecast_kind, "fast_forecaster", poisoning)
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(path), "--run", "tiny",
                                 "--batch-size", "3"])
    assert result.exit_code == 1, result.output
    con = connect(ingested, read_only=True)
    errors = con.execute("select scenario_id, source_uri, error from ingest_errors where stage = 'predict'").fetchall()
    assert len(errors) == 2 and {e[1] for e in errors} == {str(path.resolve())}
    assert {e[2] for e in errors} == {"non-finite forecast: NaN, infinite or missing positions",
                                      "non-finite forecast: NaN, infinite or missing probabilities"}
    bad = {e[0] for e in errors}
    note = [line for line in result.output.splitlines() if line.startswith("note: 2 scenario(s) left out of run tiny")]
    assert len(note) == 1 and all(scenario_id in note[0] for scenario_id in bad)
    stored = {r[0] for r in con.execute("select distinct scenario_id from predictions where run = 'tiny'").fetchall()}
    everything = {r[0] for r in con.execute("select scenario_id from scenarios").fetchall()}
    assert stored == everything - bad and len(stored) == 6
    assert con.execute("select num_scenarios from runs where run = 'tiny'").fetchall() == [(6,)]
    overall = compute_metrics(con, ["tiny"]).to_pylist()[0]
    assert overall["count"] == 6 and all(np.isfinite(overall[k]) for k in overall if k not in ("run", "count"))


def test_every_write_refuses_non_finite_scenarios(tmp_path: Path) -> None:
    con = connect(tmp_path / "w.duckdb")
    gts = np.random.default_rng(0).normal(size=(4, 60, 2)).cumsum(axis=1)
    for i in range(4):
        add_scenario(con, f"sc{i}", gts[i], focal=f"f{i}")
    xy = np.repeat(gts[:, None], 2, axis=1).copy()
    probabilities = np.full((4, 2), 0.5)
    xy[1, 1, 59, 0] = np.inf
    probabilities[2, 0] = np.nan
    ids, tracks = [f"sc{i}" for i in range(4)], [f"f{i}" for i in range(4)]
    written = store.store_run(con, store.RunInfo("sub", "submission", checkpoint_path="/in.parquet"),
                              store.predictions_table(ids, tracks, xy, probabilities))
    assert written.scenarios == 2 and [(f.scenario_id, f.stage, f.source_uri) for f in written.rejected] == [
        ("sc1", "import_submission", "/in.parquet"), ("sc2", "import_submission", "/in.parquet")]
    assert con.execute("select distinct scenario_id from predictions order by 1").fetchall() == [("sc0",), ("sc3",)]
    assert np.isfinite(compute_metrics(con, ["sub"]).to_pylist()[0]["minFDE6"])
    # all non-finite: the run is kept as it was, the rejections recorded
    with pytest.raises(store.EmptyRunError, match="all 2 scenarios were rejected: sc1, sc2"):
        store.write_run(con, store.RunInfo("sub", "cv"), store.predictions_table(ids[1:3], tracks[1:3], xy[1:3], probabilities[1:3]))
    assert con.execute("select distinct scenario_id from predictions order by 1").fetchall() == [("sc0",), ("sc3",)]
    assert con.execute("select source_uri, stage, count(*) from ingest_errors group by all order by 1").fetchall() == [
        ("/in.parquet", "import_submission", 2), ("cv", "predict", 2)]
    con.close()
