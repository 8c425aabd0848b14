"""A fresh database trains a tiny multi-agent model, predicts, and the joint forecasts land in joint_predictions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

import fmae_eval.api as fmae
from fmae_eval.cli import app
from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX
from fmae_eval.database.db import connect
from fmae_eval.features import constants
from fmae_eval.features.extract import extract_batch
from fmae_eval.models import PretrainModel, collate, load_model, save_checkpoint
from fmae_eval.models.nets.multiagent import scored_agents
from fmae_eval.predict.model_runner import local_to_world
from tests.consistency import assert_consistent
from tests.models.helpers import TINY_PRETRAIN, lightning_checkpoint
from tests.predict.helpers import tiny_forecast_checkpoint

from .model_helpers import paper_multiagent_state_dict

runner = CliRunner()
TINY = ["--size", "tiny", "--epochs", "1", "--batch-size", "4", "--warmup-epochs", "0"]
MODES = 6


@pytest.fixture
def db(synth_dataset: Path, tmp_path: Path) -> Path:
    path = tmp_path / "ma.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(path)]).exit_code == 0
    return path


def _rows(db: Path, sql: str, params: list | None = None) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()


def _scored_tracks(db: Path) -> dict[str, int]:
    """Scored tracks (category 2, 3) with a state at the current step, per scenario."""
    return dict(_rows(db, f"""
        with steps as (select scenario_id, list_sort(list_distinct(list(timestep))) as t from object_states group by 1)
        select o.scenario_id, count(distinct o.track_id) from object_states o join steps s using (scenario_id)
        where o.timestep = s.t[{AV2_CURRENT_TIMESTEP_INDEX + 1}] and o.object_category >= 2 group by 1"""))


def _check_run(db: Path, run: str, scenarios: dict[str, int]) -> None:
    assert _rows(db, "select task, num_scenarios, num_modes from runs where run = ?", [run]) == [
        ("multi-agent", len(scenarios), MODES)]
    counts = dict(_rows(db, "select scenario_id, count(*) from joint_predictions where run = ? group by 1", [run]))
    assert counts == {s: n * MODES for s, n in scenarios.items()}
    # the worlds of a scenario sum to 1; every track's row of a world has the world's probability
    worlds = _rows(db, """select scenario_id, sum(p), max(n) from (
                            select scenario_id, mode, any_value(probability) as p, count(distinct probability) as n
                            from joint_predictions where run = ? group by all) group by 1""", [run])
    for _, total, distinct in worlds:
        assert abs(total - 1.0) < 1e-9 and distinct == 1
    assert _rows(db, "select count(*) from predictions where run = ?", [run]) == [(0,)]


def test_scratch_then_predict_writes_every_scored_tracks_joint_modes(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "ma"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), "--task", "multi-agent",
                                 *TINY])
    assert result.exit_code == 0, result.output
    assert "AvgMinFDE6" in result.output and "ActorMR6" in result.output
    model, info = load_model(out / "best.ckpt")
    assert info.model_kind == "multiagent" and info.feature_version == str(constants.MULTIAGENT_FEATURE_VERSION)
    assert json.loads((out / "config.json").read_text())["config"]["task"] == "multi-agent"
    (terms,) = _rows(db, "select val_terms from train_epochs")[0]
    assert {"reg_loss", "cls_loss", "AvgMinADE6", "AvgMinFDE6", "ActorMR6"} <= set(dict(terms))
    assert _rows(db, "select best_metric_name from train_runs") == [("AvgMinFDE6",)]
    assert _rows(db, "select count(*) from scenario_features_multiagent") == [(8,)]
    assert _rows(db, "select count(*) from scenario_features") == [(0,)]

    predicted = runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(out / "best.ckpt"),
                                    "--run", "ma"])
    assert predicted.exit_code == 0, predicted.output
    scored = _scored_tracks(db)
    assert min(scored.values()) >= 2
    _check_run(db, "ma", scored)

    # the stored rows are the model's forecasts, moved to the world frame
    con = connect(db, read_only=True)
    try:
        ids = sorted(scored)[:2]
        features, _ = extract_batch(con, ids, task="multi-agent")
    finally:
        con.close()
    batch = collate([f.to_sample() for f in features])
    with torch.no_grad():
        out_ = model(batch)
    local = out_["y_hat"].double() + batch["x_centers"].double()[:, None, :, None, :]
    world = local_to_world(local.numpy(), np.array([f.origin_xy for f in features]), np.array([f.theta for f in features]))
    probability = torch.softmax(out_["pi"].double(), -1).numpy()
    mask = scored_agents(batch)
    for b, f in enumerate(features):
        for n in torch.nonzero(mask[b]).flatten().tolist():
            rows = _rows(db, "select mode, probability, x, y from joint_predictions where run = 'ma' and "
                             "scenario_id = ? and track_id = ? order by mode", [f.scenario_id, f.track_ids[n]])
            assert len(rows) == MODES
            for mode, p, x, y in rows:
                np.testing.assert_allclose(p, probability[b, mode], rtol=1e-5)  # batched with others: float32 rounding
                np.testing.assert_allclose(np.stack([x, y], -1), world[b, mode, n], atol=1e-3)
    assert_consistent(db)

    # the epoch's validation metrics (torch) are the SQL metrics of the same model on the same scenarios
    assert runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(out / "best.ckpt"), "--run", "ma-val",
                               "--split", "val"]).exit_code == 0
    sql_metrics = fmae.open(db).metrics("ma-val", task="multi-agent").row(0, named=True)
    for name in ("AvgMinADE6", "AvgMinFDE6", "ActorMR6"):
        assert dict(terms)[name] == pytest.approx(sql_metrics[name], rel=1e-4), name


def test_finetune_from_a_pretraining_checkpoint_takes_its_encoder(db: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "mae.ckpt", PretrainModel(TINY_PRETRAIN), "pretrain", TINY_PRETRAIN, "1")
    out = tmp_path / "ft"
    result = runner.invoke(app, ["train", "finetune", "--db", str(db), "--out", str(out), "--init", str(init),
                                 "--task", "multi-agent", "--epochs", "1", "--batch-size", "4", "--warmup-epochs", "0"])
    assert result.exit_code == 0, result.output
    transfer = json.loads((out / "transfer.json").read_text())
    assert sorted(transfer["left_at_init"]) == sorted(
        ["one_hot_mask",
         *(f"{head}.mlp.{i}.{p}" for head in ("prob_decoder", "traj_decoder") for i in (0, 2, 4)
           for p in ("weight", "bias"))])
    assert load_model(out / "last.ckpt")[1].model_kind == "multiagent"


def test_predict_task_must_match_the_checkpoint(db: Path, tmp_path: Path) -> None:
    single = tiny_forecast_checkpoint(tmp_path / "single.ckpt")
    result = runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(single), "--run", "x",
                                 "--task", "multi-agent"])
    assert result.exit_code == 2 and "is a single-agent model, but --task multi-agent was asked" in result.output
    paper = tmp_path / "paper_ma.ckpt"
    torch.save(lightning_checkpoint(paper_multiagent_state_dict(seed=1)), paper)
    result = runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(paper), "--run", "x",
                                 "--task", "single-agent"])
    assert result.exit_code == 2 and "is a multi-agent model, but --task single-agent was asked" in result.output
    assert _rows(db, "select count(*) from runs") == [(0,)]
    # the paper's multi-agent checkpoint forecasts, no flag needed
    result = runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(paper), "--run", "paper"])
    assert result.exit_code == 0, result.output
    _check_run(db, "paper", _scored_tracks(db))


def test_a_scenario_without_a_scored_track_is_rejected_and_recorded(synth_dataset: Path, tmp_path: Path) -> None:
    root = tmp_path / "data"
    shutil.copytree(synth_dataset, root)
    scenario = sorted((root / "train").iterdir())[0]
    parquet = next(scenario.glob("scenario_*.parquet"))
    table = pq.read_table(parquet)
    category = pc.if_else(pc.greater_equal(table["object_category"], 2), 1, table["object_category"])
    pq.write_table(table.set_column(table.schema.get_field_index("object_category"), "object_category",
                                    category.cast(table.schema.field("object_category").type)), parquet)
    db = tmp_path / "ma.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(root), "--db", str(db)]).exit_code == 0
    paper = tmp_path / "paper_ma.ckpt"
    torch.save(lightning_checkpoint(paper_multiagent_state_dict(seed=1)), paper)
    result = runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(paper), "--run", "ma"])
    assert result.exit_code == 1, result.output
    assert "1 scenario(s) left out of run ma" in result.output and scenario.name in result.output
    scored = _scored_tracks(db)
    assert scenario.name not in scored and len(scored) == 7
    _check_run(db, "ma", scored)
    assert _rows(db, "select scenario_id, stage from ingest_errors where error like '%no scored track%'") == [
        (scenario.name, "predict")]
    assert_consistent(db)
