"""`fmae export parquet`: hive-partitioned Parquet that DuckDB reads as it is, and `fmae metrics --db FOLDER`
giving the database's metrics."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.database.parquet_folder import MANIFEST
from fmae_eval.errors import FmaeError
from tests.helpers import approx_rows, ingest_into
from tests.predict.helpers import tiny_forecast_checkpoint

runner = CliRunner()


def _ok(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.stdout


@pytest.fixture(scope="module")
def exported(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(database, export folder): 8 scenarios, features, a cv run and a model run, exported."""
    folder = tmp_path_factory.mktemp("export")
    db = ingest_into(folder / "src.duckdb", synth_dataset, features=True)
    _ok("predict", "--db", str(db), "--run", "cv", "--model", "cv")
    checkpoint = tiny_forecast_checkpoint(folder / "tiny.ckpt")
    _ok("predict", "--db", str(db), "--run", "tiny", "--checkpoint", str(checkpoint))
    _ok("predict", "--db", str(db), "--run", "macv", "--model", "cv", "--task", "multi-agent")
    out = folder / "export"
    assert "exported" in _ok("export", "parquet", "--db", str(db), "--out", str(out))
    return db, out


def test_duckdb_reads_the_folder_as_hive_partitioned_parquet(exported) -> None:
    db, out = exported
    assert (out / MANIFEST).is_file()
    with Database(db).reader() as con:
        cities = con.execute("select distinct split, city from scenarios order by 1, 2").fetchall()
        tables = [r[0] for r in con.execute("select table_name from information_schema.tables "
                                            "where table_schema = 'main' and table_type = 'BASE TABLE'").fetchall()]
        counts = {t: con.execute(f'select count(*) from "{t}"').fetchall()[0][0] for t in tables}
        states = con.execute("select o.scenario_id, s.split, s.city, count(*), sum(o.position_x) from object_states o "
                             "join scenarios s using (scenario_id) group by all order by 1").fetchall()
        predictions = con.execute("select run, count(*), sum(probability) from predictions group by 1 order by 1"
                                  ).fetchall()
    plain = duckdb.connect()  # no fmae: what any engine sees
    for split, city in cities:
        assert (out / "object_states" / f"split={split}" / f"city={city}").is_dir()
    for table, count in counts.items():
        files = str(out / table / "**" / "*.parquet")
        assert plain.execute(f"select count(*) from read_parquet('{files}', hive_partitioning = true)"
                             ).fetchall()[0][0] == count, table
    read_states = plain.execute(
        f"select scenario_id, split, city, count(*), sum(position_x) from read_parquet('{out}/object_states/**/*.parquet',"
        " hive_partitioning = true) group by all order by 1").fetchall()
    assert read_states == approx_rows(states)
    assert sorted((out / "predictions").iterdir()) == [out / "predictions" / "run=cv", out / "predictions" / "run=tiny"]
    assert plain.execute(f"select run, count(*), sum(probability) from read_parquet('{out}/predictions/**/*.parquet', "
                         "hive_partitioning = true) group by 1 order by 1").fetchall() == approx_rows(predictions)


@pytest.mark.parametrize("by", ["overall", "city", "trajectory_type", "difficulty"])
def test_metrics_on_the_export_equal_the_databases(exported, by: str) -> None:
    db, out = exported
    args = ["metrics", "--run", "cv", "--run", "tiny", "--by", by, "--format", "json"]
    from_export, from_db = json.loads(_ok(*args, "--db", str(out))), json.loads(_ok(*args, "--db", str(db)))
    assert len(from_export) == len(from_db) > 0
    for a, b in zip(from_export, from_db):  # averages summed in another order: equal to the last bits
        assert a.keys() == b.keys()
        assert a == {k: pytest.approx(v, rel=1e-12) if isinstance(v, float) else v for k, v in b.items()}


@pytest.mark.parametrize("by", ["overall", "city", "difficulty"])
def test_multi_agent_runs_are_exported_by_run_and_score_the_same(exported, by: str) -> None:
    db, out = exported
    assert sorted((out / "joint_predictions").iterdir()) == [out / "joint_predictions" / "run=macv"]
    assert (out / "scored_ground_truth").is_dir()
    args = ["metrics", "--run", "macv", "--task", "multi-agent", "--by", by, "--format", "json"]
    from_export, from_db = json.loads(_ok(*args, "--db", str(out))), json.loads(_ok(*args, "--db", str(db)))
    assert len(from_export) == len(from_db) > 0
    for a, b in zip(from_export, from_db):
        assert a == {k: pytest.approx(v, rel=1e-12) if isinstance(v, float) else v for k, v in b.items()}


def test_the_export_is_read_only_and_keeps_the_tables_columns(exported, tmp_path: Path) -> None:
    db, out = exported
    assert _ok("sql", "select count(*) as n from scenarios", "--db", str(out), "--format", "csv").splitlines()[1:] == ["8"]
    with Database(db).reader() as con:
        expected = con.sql("select * from scenarios order by scenario_id").to_arrow_table()
        features = con.sql("select * from scenario_features order by scenario_id").to_arrow_table()
    with Database(out).reader() as con:
        assert con.sql("select * from scenarios order by scenario_id").to_arrow_table().equals(expected)
        assert con.sql("select * from scenario_features order by scenario_id").to_arrow_table().equals(features)
        assert con.execute("select count(*) from train_runs").fetchall() == [(0,)]  # an empty table, typed
    with pytest.raises(FmaeError, match="is a Parquet export .* which is read-only"):
        Database(out).connect(read_only=False)
    assert runner.invoke(app, ["predict", "--db", str(out), "--run", "x", "--model", "cv"]).exit_code == 2
    again = runner.invoke(app, ["export", "parquet", "--db", str(db), "--out", str(out)])
    assert again.exit_code == 2 and "--replace" in again.output
    assert runner.invoke(app, ["export", "parquet", "--db", str(db), "--out", str(out), "--replace"]).exit_code == 0
    assert not list(out.parent.glob(f".{out.name}.*"))  # nothing partial or old left beside it
