"""`fmae sql`: ad-hoc SQL and named queries, in every output format."""

from __future__ import annotations

import json
import shutil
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


def _refused(args: list[str]) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, (args, result.output)
    assert isinstance(result.exception, SystemExit), (args, result.exception)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: query "), (args, result.output)
    return lines[0]


@pytest.mark.parametrize("write", [False, True])
def test_a_query_reaches_nothing_but_the_database(db: Path, tmp_path: Path, write: bool) -> None:
    """Issue 22 #2: read-only (and --write) means for the machine too: no file written or read
    beside the database, no other database attached, no extension installed, no setting changed."""
    other = tmp_path / "other.duckdb"
    shutil.copy(db, other)  # another fmae database, which COPY ... TO would destroy
    before = other.read_bytes()
    secret = tmp_path / "secret.csv"
    secret.write_text("a,b\n1,2\n")
    mode = ["--write"] if write else []
    for statement in (
        f"copy (select 'owned') to '{tmp_path / 'PWNED.txt'}'",
        f"copy (select * from scenarios) to '{other}' (format csv)",
        f"export database '{tmp_path / 'dump'}'",
        f"select * from read_text('{secret}')",
        f"select * from read_csv('{secret}')",
        f"select * from '{secret}'",
        f"select * from read_parquet('{tmp_path}/*.parquet')",
        f"attach '{other}' as other",
        f"attach '{tmp_path / 'new.duckdb'}' as new",
        "install httpfs",
        "load httpfs",
        "select * from read_parquet('https://example.com/x.parquet')",
        "set enable_external_access = true",
        "set lock_configuration = false",
    ):
        _refused(["sql", statement, "--db", str(db), *mode])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.duckdb", "secret.csv"]
    assert other.read_bytes() == before


def test_allow_dir_lets_a_query_read_a_folder_and_write_nothing(db: Path, tmp_path: Path) -> None:
    """--allow-dir DIR: the query reads the files under DIR; it still writes nothing, there or elsewhere."""
    shared = tmp_path / "shared"
    shared.mkdir()
    (shared / "cities.csv").write_text("city,label\nPIT,pittsburgh\n")
    outside = tmp_path / "outside.csv"
    outside.write_text("a\n1\n")
    allow = ["--allow-dir", str(shared)]
    read = runner.invoke(app, ["sql", f"select label from read_csv('{shared / 'cities.csv'}')", "--db", str(db),
                               *allow, "--format", "csv"])
    assert read.exit_code == 0 and read.stdout.splitlines() == ['"label"', '"pittsburgh"'], read.output
    _refused(["sql", f"select * from read_csv('{outside}')", "--db", str(db), *allow])
    _refused(["sql", f"select * from read_csv('{shared}/../outside.csv')", "--db", str(db), *allow])
    line = _refused(["sql", f"copy (select 1) to '{shared / 'x.csv'}'", "--db", str(db), *allow])
    assert "COPY" in line and "--allow-dir" in line
    _refused(["sql", f"attach '{shared / 'new.duckdb'}' as n", "--db", str(db), *allow, "--write"])
    _refused(["sql", f"select 1; export database '{shared}'", "--db", str(db), *allow])
    assert sorted(p.name for p in shared.iterdir()) == ["cities.csv"]
    out = tmp_path / "result.csv"  # --out is written by fmae, not by the query
    saved = runner.invoke(app, ["sql", "select count(*) as n from scenarios", "--db", str(db), "--format", "csv",
                                "--out", str(out)])
    assert saved.exit_code == 0 and out.read_text().splitlines() == ['"n"', "8"]


def test_the_workspace_sql_is_closed_too(db: Path, tmp_path: Path) -> None:
    """The notebook's `fmae.open(db).sql` runs on the same closed connection as `fmae sql`."""
    import duckdb

    import fmae_eval

    secret = tmp_path / "secret.txt"
    secret.write_text("not yours")
    workspace = fmae_eval.open(db)
    assert workspace.sql("select count(*) as n from scenarios")["n"].to_list() == [8]
    with pytest.raises(duckdb.PermissionException):
        workspace.sql(f"select * from read_text('{secret}')")
    with pytest.raises(duckdb.PermissionException):
        workspace.sql(f"copy (select 1) to '{tmp_path / 'x.csv'}'")
    assert not (tmp_path / "x.csv").exists()


def test_numbers_print_as_duckdb_gives_them_and_align_right(db: Path) -> None:
    """round(x, 2) prints with its own decimals (not padded to four); a sum() of integers (a
    HUGEINT, a decimal in Arrow) aligns right like every number and is an integer in JSON."""
    query = ("select x, round(v, 2) as r, sum(n) as s from (values ('a', 1.0 / 3, 1), ('b', 2.5, 1000)) t(x, v, n) "
             "group by x, v order by x")
    table = runner.invoke(app, ["sql", query, "--db", str(db)])
    assert table.exit_code == 0, table.output
    assert "0.33" in table.output and "0.3300" not in table.output and "2.5000" not in table.output
    rows = {line.split()[1]: line for line in table.output.splitlines() if line.split()[1:2] in (["a"], ["b"])}
    # right-aligned: "1" ends in the column where "1000" ends, and so do 0.33 and 2.5
    assert rows["a"].index(" 1 ") + 1 == rows["b"].index(" 1000 ") + 4
    assert rows["a"].index("0.33") + 3 == rows["b"].index("2.5") + 2
    as_json = runner.invoke(app, ["sql", query, "--db", str(db), "--format", "json"])
    got = json.loads(as_json.stdout)
    assert [type(r["s"]) for r in got] == [int, int] and [r["s"] for r in got] == [1, 1000]
    assert [r["r"] for r in got] == pytest.approx([0.33, 2.5], abs=1e-9)


def test_named_query_counts_are_integers(db: Path) -> None:
    """The summed counts of the named queries come back as integers, not decimal strings."""
    splits = runner.invoke(app, ["sql", "--query", "scenarios_by_split_city", "--db", str(db), "--format", "json"])
    rows = json.loads(splits.stdout)
    assert all(type(r[k]) is int for r in rows for k in ("scenarios", "tracks", "lane_segments"))
    with connect(db, read_only=True) as con:
        assert sum(r["tracks"] for r in rows) == con.execute("select sum(num_tracks) from scenarios").fetchone()[0]
    objects = runner.invoke(app, ["sql", "--query", "object_type_counts", "--db", str(db), "--format", "json"])
    assert all(type(r["object_states"]) is int for r in json.loads(objects.stdout))
