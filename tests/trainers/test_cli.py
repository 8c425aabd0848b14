"""`fmae train ...` and `fmae experiment ...` through typer's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

import trainers.data
from fmae_eval.cli import app
from fmae_eval.models import ForecastModel, save_checkpoint
from fmae_eval.models.sizes import forecast_config
from tests.trainers.helpers import make_db, random_reader, rows

runner = CliRunner()
TINY = ["--size", "tiny", "--batch-size", "8", "--warmup-epochs", "0"]


@pytest.fixture
def db(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(trainers.data, "read_cached_features", random_reader)
    # the scenarios have no object states to featurise: the random reader stands in for the cache
    monkeypatch.setattr(trainers.data, "build_missing_features", lambda *args, **kwargs: 0)
    return make_db(tmp_path / "fmae.duckdb")


def test_train_scratch_by_city_prints_progress_and_metrics(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "by-city"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), "--epochs", "1", *TINY,
                                 "--cities", "miami,pittsburgh,austin", "--val-split", "",
                                 "--val-cities", "dearborn,palo-alto,washington-dc"])
    assert result.exit_code == 0, result.output
    assert "scenarios/s" in result.output and "minFDE6" in result.output
    assert rows(db, "select num_train_scenarios, num_val_scenarios from train_runs") == [(12, 15)]
    assert (out / "best.ckpt").exists()


@pytest.mark.parametrize(
    ("where", "message"),
    [
        ("scenario_id in (select run_name from train_epochs)", "subqueries are not allowed"),
        ("1 = 1; drop table scenarios", "not a valid SQL expression"),
        ("no_such_column > 3", "unknown column no_such_column"),
    ],
)
def test_bad_where_is_one_line_and_writes_nothing(db: Path, tmp_path: Path, where: str, message: str) -> None:
    out = tmp_path / "bad"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), *TINY, "--where", where])
    assert result.exit_code == 2
    assert message in result.output and result.output.startswith("error:")
    assert not out.exists() and not (tmp_path / ".bad.partial").exists()


def test_finetune_refuses_a_forecasting_checkpoint(db: Path, tmp_path: Path) -> None:
    model = ForecastModel(forecast_config("tiny"))
    ckpt = save_checkpoint(tmp_path / "forecast.ckpt", model, "forecast", model.config, None)
    result = runner.invoke(app, ["train", "finetune", "--db", str(db), "--out", str(tmp_path / "ft"),
                                 "--init", str(ckpt)])
    assert result.exit_code == 2
    assert "is a forecast checkpoint, but fine-tuning starts from a pre-training one" in result.output


def test_missing_database_is_a_clear_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["train", "scratch", "--db", str(tmp_path / "none.duckdb"), "--out",
                                 str(tmp_path / "x")])
    assert result.exit_code == 2 and "no such database" in result.output


def test_experiment_prints_the_table(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "exp"
    result = runner.invoke(app, ["experiment", "pretrain-vs-scratch", "--db", str(db), "--out", str(out),
                                 "--size", "tiny", "--pretrain-epochs", "1", "--finetune-epochs", "1",
                                 "--warmup-epochs", "0", "--batch-size", "8"])
    assert result.exit_code == 0, result.output
    for label in ("constant velocity", "scratch", "pretrain + finetune", "minADE6", "minFDE6", "MR6"):
        assert label in result.stdout  # the result table is the command's result: stdout
    assert "epoch 1/1" not in result.stdout  # progress is on stderr
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results["rows"]] == ["constant velocity", "scratch", "pretrain + finetune"]
    assert results["transfer"]["loaded_count"] > 0
    assert sorted(r[0] for r in rows(db, "select name from train_runs")) == ["exp-finetune", "exp-pretrain",
                                                                           "exp-scratch"]
