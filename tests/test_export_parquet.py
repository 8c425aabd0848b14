"""`fmae export parquet`: hive-partitioned Parquet that DuckDB reads as it is, and `fmae metrics --db FOLDER`
giving the database's metrics."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import duckdb
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database import parquet_folder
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
        for table in ("object_states", "ground_truth"):  # scenario-keyed tables go by their scenario's split and city
            assert (out / table / f"split={split}" / f"city={city}").is_dir(), table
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
    assert (out / "ground_truth").is_dir()  # the one ground-truth table (its scored rows: scored_ground_truth)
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


def _tampered(exported, tmp_path: Path, change) -> Path:
    """A copy of the export whose manifest `change(manifest)` edits in place."""
    _, out = exported
    copy = tmp_path / "shared-export"
    shutil.copytree(out, copy)
    manifest = json.loads((copy / MANIFEST).read_text())
    change(manifest)
    (copy / MANIFEST).write_text(json.dumps(manifest))
    return copy


def _column(manifest: dict, table: str, index: int, value: list) -> None:
    manifest["tables"][table]["columns"][index] = value


def _attacks(target: Path) -> dict:
    """Manifest edits that, pasted into SQL, would write `target` (the file the attack tries to create)."""
    injected = f"VARCHAR where false; copy (select 'owned') to '{target}'; select null::VARCHAR"
    in_partition = f"VARCHAR as run from (select 1 as run); copy (select 'owned') to '{target}'; select null::VARCHAR"
    return {
        "type of an empty table's column": lambda m: _column(m, "train_runs", 0, ["run", injected]),
        "type of a partition column": lambda m: _column(
            m, "predictions", [c[0] for c in m["tables"]["predictions"]["columns"]].index("run"), ["run", in_partition]),
        "column name": lambda m: _column(m, "train_runs", 0, [f"run\" from (select 1); copy (select 1) to '{target}'; --",
                                                             "VARCHAR"]),
        "table name": lambda m: m["tables"].update({f"x as select 1; copy (select 1) to '{target}'; --":
                                                    m["tables"]["runs"]}),
        "partition name": lambda m: m["tables"]["predictions"].update(
            {"partition_by": [f"run': varchar}}); copy (select 1) to '{target}'; --"]}),
    }


@pytest.mark.parametrize("attack", list(_attacks(Path("x"))))
def test_a_manifest_cannot_run_sql(exported, tmp_path: Path, attack: str) -> None:
    """Issue 22 #1: names and types from the manifest are checked against fmae's schema and the
    allowed DuckDB types, never pasted into SQL: the attack writes nothing and is one line."""
    target = tmp_path / "PWNED.txt"
    copy = _tampered(exported, tmp_path, _attacks(target)[attack])
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv"])
    assert not target.exists()
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit)  # a message, no traceback
    assert result.output.startswith(f"error: {copy / MANIFEST}: ") and "export it again" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_an_export_connection_reads_nothing_outside_its_folder(exported, tmp_path: Path) -> None:
    """The export's connection is closed before any of its SQL runs: no file outside the folder, no setting."""
    _, out = exported
    secret = tmp_path / "secret.txt"
    secret.write_text("not yours")
    with Database(out).reader() as con:
        for statement in (f"select * from read_text('{secret}')", f"copy (select 1) to '{tmp_path / 'x.csv'}'",
                          "set enable_external_access = true", "install httpfs"):
            with pytest.raises(duckdb.Error):
                con.execute(statement)
    assert not (tmp_path / "x.csv").exists()


def test_a_truncated_parquet_file_is_one_line(exported, tmp_path: Path) -> None:
    """Issue 22 #18: a damaged file of an export is named, with what to do, before any query runs."""
    copy = _tampered(exported, tmp_path, lambda m: None)
    victim = sorted((copy / "object_states").rglob("*.parquet"))[-1]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert result.output.startswith(f"error: {copy / 'object_states'}: ") and "export it again" in result.output
    assert len(result.output.strip().splitlines()) == 1
    gone = _tampered(exported, tmp_path / "gone", lambda m: None)
    sorted((gone / "predictions").rglob("*.parquet"))[0].unlink()
    result = runner.invoke(app, ["metrics", "--db", str(gone), "--run", "cv"])
    assert result.exit_code == 2 and "the manifest says" in result.output, result.output


def test_a_table_missing_from_the_manifest_is_one_line(exported, tmp_path: Path) -> None:
    """Issue 22 #18: a manifest without `runs` is refused by name; the table never resolves to a
    Python variable of fmae's called `runs` (replacement scans are off)."""
    copy = _tampered(exported, tmp_path, lambda m: m["tables"].pop("runs"))
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert result.output.startswith(f"error: {copy / MANIFEST}: lists no table runs")
    assert len(result.output.strip().splitlines()) == 1


def test_no_fmae_connection_reads_python_variables(exported) -> None:
    """DuckDB's replacement scan would read a caller's local DataFrame or Arrow table for an unknown
    table name; on fmae's connections (database, export, writer) it is off."""
    db, out = exported
    some_local = pa.table({"a": [1]})
    assert some_local.num_rows == 1
    for path, read_only in ((db, True), (out, True), (db, False)):
        con = Database(path).connect(read_only=read_only)
        try:
            with pytest.raises(duckdb.CatalogException, match="some_local"):
                con.sql("select * from some_local").fetchall()
        finally:
            con.close()


def test_a_damaged_page_is_one_line(exported, tmp_path: Path) -> None:
    """A file whose data pages are damaged (its length intact) is one line, no traceback, found when the
    export is opened or when a query reads it (the metrics then say to export it again)."""
    copy = _tampered(exported, tmp_path, lambda m: None)
    victim = max((copy / "predictions").rglob("*.parquet"), key=lambda p: p.stat().st_size)
    data = bytearray(victim.read_bytes())
    for at in range(8, len(data) // 2):  # the column chunks (zstd pages); the footer is at the end
        data[at] ^= 0x5A
    victim.write_bytes(bytes(data))
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv", "--run", "tiny"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), (result.output, result.exception)
    assert "export it again" in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("entry", ["link", "fifo"])
def test_an_export_holds_only_folders_and_regular_files(exported, tmp_path: Path, entry: str) -> None:
    """A link in a shared export could point its views at a Parquet file outside it (and a FIFO
    would hang the read): refused by name before anything is read."""
    copy = _tampered(exported, tmp_path, lambda m: None)
    elsewhere = tmp_path / "elsewhere.parquet"
    victim = copy / "runs" / "data_0.parquet"
    shutil.copy(victim, elsewhere)
    victim.unlink()
    if entry == "link":
        victim.symlink_to(elsewhere)
    else:
        os.mkfifo(victim)
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert result.output.startswith(f"error: {victim}: is ") and "export it again" in result.output


@pytest.mark.parametrize("entry", ["fifo", "huge"])
def test_a_manifest_that_is_a_fifo_or_too_large_is_one_line(exported, tmp_path: Path, entry: str) -> None:
    """The manifest is read like every other input: only a regular file, at most its size limit."""
    copy = _tampered(exported, tmp_path, lambda m: None)
    manifest = copy / parquet_folder.MANIFEST
    manifest.unlink()
    if entry == "fifo":
        os.mkfifo(manifest)
    else:
        with manifest.open("wb") as out:
            out.truncate(parquet_folder.MANIFEST_MAX_BYTES + 1)
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert "export it again" in result.output and len(result.output.strip().splitlines()) == 1, result.output


def test_an_export_made_before_the_one_ground_truth_table_is_one_line_to_export_again(exported, tmp_path: Path) -> None:
    """An export of a file from before migration 040 holds the tables focal_ground_truth and
    scored_ground_truth, no ground_truth: exports are not migrated, so it is refused in one line."""
    import shutil

    from fmae_eval.exports.parquet import export_parquet
    from tests.older_files import before_one_ground_truth_table

    db, _ = exported
    old_db = tmp_path / "old.duckdb"
    shutil.copy(db, old_db)
    before_one_ground_truth_table(old_db)
    old_out = tmp_path / "old-export"
    with duckdb.connect(str(old_db), read_only=True) as con:  # the export writer as it was: every table there is
        versions = sorted(r[0] for r in con.execute("select version from schema_version").fetchall())
        export_parquet(con, old_out, versions)
    assert (old_out / "focal_ground_truth").is_dir() and not (old_out / "ground_truth").exists()
    result = runner.invoke(app, ["metrics", "--db", str(old_out), "--run", "cv"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert len(result.output.strip().splitlines()) == 1 and "export it again" in result.output
