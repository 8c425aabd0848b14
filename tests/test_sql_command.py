"""`fmae sql`: ad-hoc SQL and named queries, in every output format."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect

runner = CliRunner()


@pytest.fixture(scope="module")
def db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sql") / "f.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(path)]).exit_code == 0
    return path


def test_ad_hoc_query_formats(db: Path, tmp_path: Path) -> None:
    query = "select split, count(*) as n from scenarios group by split order by split"
    table = runner.invoke(app, ["sql", query, "--db", str(db)])
    assert table.exit_code == 0 and "train" in table.output and "val" in table.output
    as_json = runner.invoke(app, ["sql", query, "--db", str(db), "--format", "json"])
    assert json.loads(as_json.stdout) == [{"split": "train", "n": 6}, {"split": "val", "n": 2}]
    as_csv = runner.invoke(app, ["sql", query, "--db", str(db), "--format", "csv"])
    assert as_csv.stdout.splitlines() == ['"split","n"', '"train",6', '"val",2']
    out = tmp_path / "r.parquet"
    saved = runner.invoke(app, ["sql", query, "--db", str(db), "--format", "parquet", "--out", str(out)])
    assert saved.exit_code == 0 and pq.read_table(out).to_pylist() == [{"split": "train", "n": 6}, {"split": "val", "n": 2}]
    nested = runner.invoke(app, ["sql", "select successors from lane_segments limit 3", "--db", str(db), "--format", "csv"])
    assert nested.exit_code == 0 and nested.stdout.startswith('"successors"')
    no_out = runner.invoke(app, ["sql", query, "--db", str(db), "--format", "parquet"])
    assert no_out.exit_code == 2 and "--out" in no_out.output


def test_named_queries_and_parameters(db: Path) -> None:
    result = runner.invoke(app, ["sql", "--query", "scenarios_by_split_city", "--db", str(db), "--format", "json"])
    assert result.exit_code == 0
    assert sum(r["scenarios"] for r in json.loads(result.stdout)) == 8
    assert runner.invoke(app, ["sql", "--query", "object_type_counts", "--db", str(db)]).exit_code == 0
    unknown = runner.invoke(app, ["sql", "--query", "nope", "--db", str(db)])
    assert unknown.exit_code == 2 and "known queries" in unknown.output
    bound = runner.invoke(app, ["sql", "select count(*) as n from scenarios where split = $s", "--param", "s=val",
                                "--db", str(db), "--format", "json"])
    assert json.loads(bound.stdout) == [{"n": 2}]
    missing = runner.invoke(app, ["sql", "--query", "metrics", "--db", str(db)])
    assert missing.exit_code == 2 and "needs --param" in missing.output


def test_read_only_by_default(db: Path) -> None:
    refused = runner.invoke(app, ["sql", "delete from ingest_errors", "--db", str(db)])
    assert refused.exit_code == 2 and "read-only" in refused.output.lower()
    allowed = runner.invoke(app, ["sql", "create table notes (t varchar)", "--db", str(db), "--write"])
    assert allowed.exit_code == 0
    con = connect(db, read_only=True)
    assert con.execute("select count(*) from notes").fetchall() == [(0,)]
    con.close()
    bad = runner.invoke(app, ["sql", "select * from nowhere", "--db", str(db)])
    assert bad.exit_code == 2 and "query failed" in bad.output
    absent = runner.invoke(app, ["sql", "select 1", "--db", str(db.parent / "absent.duckdb")])
    assert absent.exit_code == 2 and "no such database" in absent.output
