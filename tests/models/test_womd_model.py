"""The model on WOMD (docs/womd-task.md, "The model"): features, training from scratch and from a WOMD
pre-training, predict and metrics on the project's own WOMD files (fmae_eval/synth/womd.py), and the
refusals between the WOMD and the Argoverse 2 tasks."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.constants import WOMD_FUTURE_NUM_TIMESTEPS, WOMD_HISTORY_NUM_TIMESTEPS
from fmae_eval.database.db import connect
from fmae_eval.features.extract import extract_batch
from fmae_eval.models import collate, load_model
from fmae_eval.synth.womd import synthetic_womd, write_womd_file
from tests.helpers import query_rows
from tests.predict.helpers import tiny_forecast_checkpoint

runner = CliRunner()
TINY = ["--size", "tiny", "--epochs", "1", "--batch-size", "4", "--warmup-epochs", "0"]


def _ok(args: list[str]) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def womd_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("womd")
    db = folder / "womd.duckdb"
    train = write_womd_file(folder / "training.tfrecord-00000-of-00001", synthetic_womd(6, seed=1))
    val = write_womd_file(folder / "validation.tfrecord-00000-of-00001", synthetic_womd(3, seed=2))
    _ok(["ingest", "womd", str(train), str(val), "--db", str(db)])
    return db


def test_womd_features_have_the_tasks_steps(womd_db: Path) -> None:
    _ok(["features", "build", "--db", str(womd_db), "--task", "womd"])
    (built,) = query_rows(womd_db, "select count(*) from scenario_features_womd")
    assert built[0] == 9
    con = connect(womd_db, read_only=True)
    try:
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1 limit 2").fetchall()]
        features, failures = extract_batch(con, ids, task="womd")
    finally:
        con.close()
    assert not failures
    batch = collate([f.to_sample() for f in features])
    assert batch["x"].shape[-2] == WOMD_HISTORY_NUM_TIMESTEPS and batch["y"].shape[-2] == WOMD_FUTURE_NUM_TIMESTEPS
    assert batch["x_padding_mask"].shape[-1] == WOMD_HISTORY_NUM_TIMESTEPS + WOMD_FUTURE_NUM_TIMESTEPS
    for f in features:  # centred on the SDC, every track to predict kept
        assert "AV" in f.track_ids


def _womd_tracks(db: Path) -> int:
    return query_rows(db, "select count(*) from womd_ground_truth g join scenarios s using (scenario_id) "
                          "where s.split = 'val'")[0][0]


def test_scratch_predict_metrics(womd_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "scratch"
    output = _ok(["train", "scratch", "--db", str(womd_db), "--out", str(out), "--task", "womd", *TINY])
    assert "minFDE_8s" in output
    model, info = load_model(out / "best.ckpt")
    assert info.model_kind == "womd"
    assert (info.model_config.history_steps, info.model_config.future_steps) == (11, 80)
    assert query_rows(womd_db, "select best_metric_name from train_runs where name = 'scratch'") == [("minFDE_8s",)]
    _ok(["predict", "--db", str(womd_db), "--checkpoint", str(out / "best.ckpt"), "--run", "scratch",
         "--split", "val"])
    assert query_rows(womd_db, "select task, num_modes from runs where run = 'scratch'") == [("womd", 6)]
    rows = query_rows(womd_db, "select count(distinct (scenario_id, track_id)), count(*) from womd_predictions "
                               "where run = 'scratch'")
    assert rows == [(_womd_tracks(womd_db), 6 * _womd_tracks(womd_db))]
    sums = query_rows(womd_db, "select max(abs(p - 1)) from (select sum(probability) as p from womd_predictions "
                               "where run = 'scratch' group by scenario_id, track_id)")
    assert sums[0][0] < 1e-9
    metrics = _ok(["metrics", "--db", str(womd_db), "--task", "womd", "--run", "scratch", "--by", "object_type"])
    assert "FDE@8s" in metrics and "mAP@8s" in metrics

    # the torch validation metrics of the epoch are WOMD's SQL metrics of the same model on the same scenarios
    (terms,) = query_rows(womd_db, "select val_terms from train_epochs where run_name = 'scratch'")[0]
    from fmae_eval.api import open as fmae_open

    sql = fmae_open(womd_db).metrics("scratch", task="womd").row(0, named=True)
    for name in ("minADE_8s", "minFDE_8s", "MR_8s"):
        assert dict(terms)[name] == pytest.approx(sql[name], rel=1e-4, abs=1e-6), name

    # a WOMD checkpoint is refused for an Argoverse 2 task, in one line
    refused = runner.invoke(app, ["predict", "--db", str(womd_db), "--checkpoint", str(out / "best.ckpt"),
                                  "--run", "x", "--task", "single-agent"])
    assert refused.exit_code == 2 and "is a womd model, but --task single-agent was asked" in refused.output
    assert len(refused.output.strip().splitlines()) == 1


def test_pretrain_then_finetune_on_womd(womd_db: Path, tmp_path: Path) -> None:
    mae = tmp_path / "mae"
    _ok(["train", "pretrain", "--db", str(womd_db), "--out", str(mae), "--task", "womd", *TINY])
    _, info = load_model(mae / "last.ckpt")
    assert info.model_kind == "pretrain"
    assert (info.model_config.history_steps, info.model_config.future_steps) == (11, 80)
    ft = tmp_path / "ft"
    _ok(["train", "finetune", "--db", str(womd_db), "--out", str(ft), "--init", str(mae / "last.ckpt"),
         "--task", "womd", "--epochs", "1", "--batch-size", "4", "--warmup-epochs", "0"])
    model, info = load_model(ft / "last.ckpt")
    assert info.model_kind == "womd"
    _ok(["predict", "--db", str(womd_db), "--checkpoint", str(ft / "last.ckpt"), "--run", "ft", "--split", "val"])
    _ok(["metrics", "--db", str(womd_db), "--task", "womd", "--run", "ft"])

    # a WOMD pre-training cannot start an Argoverse 2 model (and the reverse), in one line
    refused = runner.invoke(app, ["train", "finetune", "--db", str(womd_db), "--out", str(tmp_path / "x"),
                                  "--init", str(mae / "last.ckpt"), *TINY[2:]])
    assert refused.exit_code != 0 and "was pre-trained on scenes of 11 history + 80 future steps" in refused.output
    assert len(refused.output.strip().splitlines()) == 1


def test_an_av2_checkpoint_is_refused_for_womd(womd_db: Path, tmp_path: Path) -> None:
    single = tiny_forecast_checkpoint(tmp_path / "single.ckpt")
    result = runner.invoke(app, ["predict", "--db", str(womd_db), "--checkpoint", str(single), "--run", "x",
                                 "--task", "womd"])
    assert result.exit_code == 2 and "is a single-agent model, but --task womd was asked" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert torch.is_tensor(torch.zeros(1))
