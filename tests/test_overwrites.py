"""No command overwrites or deletes what it did not write (issue 22, items 4, 5 and 13):

- an `--out` that is an existing DuckDB database (told by its header, whatever its name) is
  refused by `export submission`, `export mcap`, `metrics` and `sql` unless `--force`, and by the
  Python API behind them;
- `export parquet --replace` removes only the entries of the earlier export's manifest, and
  refuses, deleting nothing, when `--out` holds anything else or the database;
- the files and folders a killed export left beside its `--out` are removed by the next export.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.database.parquet_folder import MANIFEST
from fmae_eval.errors import FmaeError
from fmae_eval.exports.submission import write_submission
from fmae_eval.files import owned_prefix
from tests.consistency import assert_consistent
from tests.helpers import ingest_into

runner = CliRunner()


def _dead_pid() -> int:
    return max(int(p.name) for p in Path("/proc").glob("[0-9]*")) + 10_000  # beyond any live pid


def _run(*args: str) -> tuple[int, list[str]]:
    result = runner.invoke(app, list(args))
    return result.exit_code, [line for line in result.output.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def source(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """(database with a cv run, one of its scenario ids)."""
    db = ingest_into(tmp_path_factory.mktemp("overwrites") / "src.duckdb", synth_dataset)
    code, lines = _run("predict", "--db", str(db), "--run", "cv", "--model", "cv")
    assert code == 0, lines
    with Database(db).reader() as con:
        scenario = con.execute("select min(scenario_id) from scenarios").fetchall()[0][0]
    return db, scenario


def _other_database(path: Path) -> Path:
    con = duckdb.connect(str(path))
    con.execute("create table kept as select 42 as answer")
    con.close()
    return path


def _still_there(path: Path) -> bool:
    con = duckdb.connect(str(path), read_only=True)
    try:
        return con.execute("select answer from kept").fetchall() == [(42,)]
    finally:
        con.close()


def _commands(db: Path, scenario: str, out: Path) -> dict[str, list[str]]:
    return {
        "export submission": ["export", "submission", "--db", str(db), "--run", "cv", "--out", str(out)],
        "export mcap": ["export", "mcap", "--db", str(db), "--scenario", scenario, "--run", "cv", "--out", str(out)],
        "metrics": ["metrics", "--db", str(db), "--run", "cv", "--format", "csv", "--out", str(out)],
        "sql": ["sql", "--db", str(db), "select count(*) as n from scenarios", "--format", "csv", "--out", str(out)],
    }


@pytest.mark.parametrize("command", ["export submission", "export mcap", "metrics", "sql"])
def test_an_out_that_is_another_database_is_refused_unless_force(source, tmp_path: Path, command: str) -> None:
    db, scenario = source
    other = _other_database(tmp_path / "part-1.parquet")  # a typo between part-1.duckdb and part-1.parquet
    args = _commands(db, scenario, other)[command]
    code, lines = _run(*args)
    assert code == 2 and len(lines) == 1, lines
    assert str(other) in lines[0] and "existing DuckDB database" in lines[0] and "--force" in lines[0], lines
    assert _still_there(other)
    code, lines = _run(*args, "--force")
    assert code == 0, lines
    assert other.stat().st_size > 0 and other.read_bytes()[8:12] != b"DUCK"
    assert_consistent(db)


def test_the_python_api_refuses_the_same(source, tmp_path: Path) -> None:
    db, scenario = source
    other = _other_database(tmp_path / "log.mcap")
    with pytest.raises(FmaeError, match="existing DuckDB database"):
        api.export_mcap(db, other, scenario_ids=[scenario])
    with Database(db).reader() as con, pytest.raises(FmaeError, match="existing DuckDB database"):
        write_submission(con, "cv", other)
    assert _still_there(other)
    api.export_mcap(db, other, scenario_ids=[scenario], force=True)
    assert other.read_bytes()[8:12] != b"DUCK"


def test_killed_exports_leftovers_are_removed_by_the_next_export(source, tmp_path: Path) -> None:
    db, scenario = source
    dead, host = _dead_pid(), socket.gethostname()
    outs = {"export submission": tmp_path / "sub.parquet", "export mcap": tmp_path / "log.mcap"}
    left = {name: tmp_path / f".{out.name}.{dead}@{host}+k1ll3d.tmp" for name, out in outs.items()}
    live = {name: tmp_path / f"{owned_prefix(f'.{out.name}.')}w0rk.tmp" for name, out in outs.items()}
    for path in [*left.values(), *live.values()]:
        path.write_bytes(b"half a file")
    folder = tmp_path / "export"
    partials = [tmp_path / f".export.partial-{dead}@{host}+", tmp_path / f".export.partial-{dead}",
                tmp_path / f".export.old-{dead}@{host}+"]
    live_partial = tmp_path / owned_prefix(".export.partial-")
    for partial in [*partials, live_partial]:
        (partial / "object_states").mkdir(parents=True)
        (partial / "object_states" / "data_0.parquet").write_bytes(b"x" * 1000)
    for name, out in outs.items():
        code, lines = _run(*_commands(db, scenario, out)[name])
        assert code == 0, lines
        assert not left[name].exists() and live[name].exists(), name
    code, lines = _run("export", "parquet", "--db", str(db), "--out", str(folder))
    assert code == 0, lines
    assert not any(p.exists() for p in partials) and live_partial.exists()
    assert (folder / MANIFEST).is_file()


@pytest.fixture
def export(source, tmp_path: Path) -> Path:
    db, _ = source
    out = tmp_path / "export"
    code, lines = _run("export", "parquet", "--db", str(db), "--out", str(out))
    assert code == 0, lines
    return out


def _tables(out: Path) -> list[tuple]:
    con = duckdb.connect()
    try:
        return con.execute(f"select count(*) from read_parquet('{out}/runs/*.parquet')").fetchall()
    finally:
        con.close()


@pytest.mark.parametrize("where", ["beside", "inside a table folder", "a link"])
def test_replace_refuses_a_folder_holding_other_files_and_deletes_nothing(source, export: Path,
                                                                          where: str) -> None:
    db, _ = source
    notebook = export / "analysis.ipynb" if where == "beside" else export / "runs" / "analysis.ipynb"
    if where == "a link":
        notebook = export / "scenarios_link"
        notebook.symlink_to(export / "scenarios", target_is_directory=True)
    else:
        notebook.write_text('{"cells": []}')
    before = sorted(p.relative_to(export) for p in export.rglob("*"))
    code, lines = _run("export", "parquet", "--db", str(db), "--out", str(export), "--replace")
    assert code == 2 and len(lines) == 1, lines
    assert str(notebook.relative_to(export)) in lines[0] and "besides the export" in lines[0], lines
    assert sorted(p.relative_to(export) for p in export.rglob("*")) == before
    assert _tables(export) == [(1,)]
    notebook.unlink()
    code, lines = _run("export", "parquet", "--db", str(db), "--out", str(export), "--replace")
    assert code == 0, lines


def test_replace_refuses_the_folder_holding_the_database(source, export: Path) -> None:
    db, _ = source
    inside = export / "src.duckdb"
    inside.write_bytes(db.read_bytes())
    code, lines = _run("export", "parquet", "--db", str(inside), "--out", str(export), "--replace")
    assert code == 2 and len(lines) == 1 and "the database" in lines[0], lines
    assert inside.is_file() and (export / MANIFEST).is_file()
    assert_consistent(inside)


def test_replace_of_a_clean_export_removes_exactly_its_entries(source, export: Path) -> None:
    db, _ = source
    os.utime(export / MANIFEST, (0, 0))
    code, lines = _run("export", "parquet", "--db", str(db), "--out", str(export), "--replace")
    assert code == 0, lines
    assert (export / MANIFEST).stat().st_mtime > 0  # a new export
    assert not list(export.parent.glob(".export.*"))
