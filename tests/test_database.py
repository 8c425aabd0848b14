"""The `Database` handle: what it accepts, what it refuses, and how it keeps an old file current."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from fmae_eval import constants, sql
from fmae_eval.cli import app
from fmae_eval.database.db import Database, DatabaseLockedError
from fmae_eval.database.schema import SQL_CONSTANTS
from fmae_eval.errors import FmaeError
from tests.older_files import before_one_ground_truth_table

runner = CliRunner()


@pytest.fixture(scope="module")
def scored_db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic dataset ingested, with a constant-velocity run `cv` over its val split."""
    path = tmp_path_factory.mktemp("database") / "f.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(path), "--workers", "1"]).exit_code == 0
    assert runner.invoke(app, ["predict", "--db", str(path), "--run", "cv", "--model", "cv"]).exit_code == 0
    return path


def _copy(db: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy.duckdb"
    shutil.copy(db, target)
    return target


@pytest.mark.parametrize("text", [":memory:", ":memory:extra", "md:my_database", "motherduck:x", "s3://bucket/f.duckdb"])
def test_refuses_memory_and_urls(text: str) -> None:
    with pytest.raises(FmaeError, match="--db"):
        Database(text)


def test_refuses_a_file_of_another_kind_before_duckdb_opens_it(tmp_path: Path) -> None:
    parquet = tmp_path / "table.parquet"
    pq.write_table(pa.table({"a": [1, 2]}), parquet)
    before = parquet.read_bytes()
    for read_only in (False, True):
        with pytest.raises(FmaeError, match="not a DuckDB database file"):
            Database(parquet).connect(read_only=read_only)
    assert parquet.read_bytes() == before
    result = runner.invoke(app, ["ingest", "av2", str(tmp_path), "--db", str(parquet)])
    assert result.exit_code == 2 and "not a DuckDB database file" in result.output
    assert parquet.read_bytes() == before


def test_folder_missing_parent_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FmaeError, match="is a folder"):
        Database(tmp_path).connect(read_only=False)
    with pytest.raises(FmaeError, match="does not exist; create it first"):
        Database(tmp_path / "no" / "f.duckdb").connect(read_only=False)
    with pytest.raises(FmaeError, match="no such database"):
        Database(tmp_path / "absent.duckdb").connect(read_only=True)
    assert not (tmp_path / "absent.duckdb").exists()


def test_lock_error_is_typed_and_names_the_holder(scored_db: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    db = _copy(scored_db, tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import duckdb, sys, time; c = duckdb.connect(sys.argv[1]); print('ok', flush=True); "
         "time.sleep(60)", str(db)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ok"
        with pytest.raises(DatabaseLockedError) as caught:
            Database(db).connect(read_only=False)
        assert caught.value.pid == holder.pid
        assert f"PID {holder.pid}" in str(caught.value)
    finally:
        holder.kill()
        holder.wait()


HOLD = "import duckdb, sys, time; c = duckdb.connect(sys.argv[-1]); print('ok', flush=True); time.sleep(60)"


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="reads a holder's command line from /proc")
def test_a_lock_holder_is_named_by_its_fmae_command(scored_db: Path, tmp_path: Path) -> None:
    """Issue 22 #20: DuckDB names the holder by its executable, the Python interpreter for every fmae
    command; the error now names the command (`fmae ARGS` for fmae's console script or `-m fmae_eval`)."""
    import subprocess
    import sys

    db = _copy(scored_db, tmp_path)
    script = tmp_path / "bin" / "fmae"  # what the console script is: a Python file named fmae
    script.parent.mkdir()
    script.write_text(HOLD)
    cases = [([sys.executable, str(script), "ingest", "av2", "data dir", "--db", str(db)],
              f"fmae ingest av2 'data dir' --db {db}"),
             ([sys.executable, "-c", HOLD.replace("; ", "\n"), str(db)], f"{sys.executable} -c 'import duckdb, sys, time\\n")]
    for argv, named in cases:
        holder = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        try:
            assert holder.stdout.readline().strip() == "ok"
            with pytest.raises(DatabaseLockedError) as caught:
                Database(db).connect(read_only=False)
            message = str(caught.value)
            assert f"locked by another process ({named}" in message and f"PID {holder.pid})" in message, message
            assert "\n" not in message
        finally:
            holder.kill()
            holder.wait()


def test_sql_constants_are_the_python_ones(scored_db: Path) -> None:
    assert SQL_CONSTANTS["av2_miss_threshold_m"] == constants.AV2_MISS_THRESHOLD_M
    assert SQL_CONSTANTS["av2_current_timestep"] == constants.AV2_CURRENT_TIMESTEP_INDEX
    for read_only in (True, False):
        with Database(scored_db).connect(read_only=read_only) as con:
            for name, value in SQL_CONSTANTS.items():
                assert con.execute(f"select {name}()").fetchall() == [(value,)]


def _stored_view_sql(db: Path, name: str) -> str:
    con = duckdb.connect(str(db), read_only=True)
    try:
        return con.execute("select sql from duckdb_views() where view_name = ? and not temporary", [name]).fetchall()[0][0]
    finally:
        con.close()


def test_a_changed_view_reaches_an_old_database(scored_db: Path, tmp_path: Path) -> None:
    db = _copy(scored_db, tmp_path)
    con = duckdb.connect(str(db))  # an older fmae's definition: a different, wrong metric
    con.execute("create or replace view scenario_metrics as select run, scenario_id, -1.0 as minFDE6 from predictions")
    con.close()
    assert "-1.0" in _stored_view_sql(db, "scenario_metrics")

    # a reader sees the current definition without changing the file
    with Database(db).reader() as reader:
        values = reader.execute("select min(minFDE6) from scenario_metrics").fetchall()[0][0]
        assert values > 0
        assert {"minADE6", "MR6", "brier_minFDE6"} <= {r[0] for r in reader.execute("describe scenario_metrics").fetchall()}
    assert "-1.0" in _stored_view_sql(db, "scenario_metrics")

    # a writer replaces the stored one, so plain duckdb sees it too
    Database(db).connect(read_only=False).close()
    stored = _stored_view_sql(db, "scenario_metrics")
    assert "-1.0" not in stored and "av2_miss_threshold_m" in stored
    plain = duckdb.connect(str(db), read_only=True)
    assert plain.execute("select min(minFDE6) from scenario_metrics").fetchall()[0][0] > 0
    plain.close()


def test_a_database_of_a_newer_fmae_is_refused(scored_db: Path, tmp_path: Path) -> None:
    db = _copy(scored_db, tmp_path)
    con = duckdb.connect(str(db))
    con.execute("insert into schema_version (version, name, applied_at) values (999, 'future', current_timestamp)")
    con.close()
    for read_only in (True, False):
        with pytest.raises(FmaeError, match="made by a newer fmae"):
            Database(db).connect(read_only=read_only)
    result = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv"])
    assert result.exit_code == 2 and "newer fmae" in result.output


def test_a_database_from_before_views_moved_opens(scored_db: Path, tmp_path: Path) -> None:
    """Files made when scenario_metrics/scenario_slices were migrations 23 and 24 record those versions."""
    db = _copy(scored_db, tmp_path)
    con = duckdb.connect(str(db))
    con.execute("insert into schema_version (version, name, applied_at) values "
                "(23, 'scenario_metrics', current_timestamp), (24, 'scenario_slices', current_timestamp)")
    con.close()
    with Database(db).writer() as writer:
        assert writer.execute("select count(*) from scenario_metrics").fetchall()[0][0] > 0


def test_a_missing_or_empty_schema_folder_is_an_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    empty = tmp_path / "sql"
    (empty / "schemas" / "views").mkdir(parents=True)
    monkeypatch.setattr(sql, "_ROOT", empty)
    with pytest.raises(FmaeError, match="no schema files"):
        Database(tmp_path / "new.duckdb").connect(read_only=False)
    monkeypatch.setattr(sql, "_ROOT", tmp_path / "nowhere")
    with pytest.raises(FmaeError, match="missing; reinstall"):
        sql.migrations()


@pytest.mark.parametrize("command", [
    ["sql", "select 1 as x", "--format", "csv", "--out", "{db}"],
    ["sql", "select 1 as x", "--format", "csv", "--out", "{db}.wal"],
    ["metrics", "--run", "cv", "--format", "csv", "--out", "{db}"],
    ["export", "submission", "--run", "cv", "--out", "{db}"],
    ["export", "submission", "--run", "cv", "--out", "{link}"],
    ["export", "mcap", "--split", "val", "--run", "cv", "--out", "{db}"],
    ["export", "mcap", "--split", "val", "--out", "{db}.wal"],
    ["export", "mcap", "--split", "val", "--out", "{link}"],
])
def test_an_output_that_is_the_database_is_refused(command: list[str], scored_db: Path, tmp_path: Path) -> None:
    db = _copy(scored_db, tmp_path)
    link = tmp_path / "link.duckdb"
    link.symlink_to(db)
    before = db.read_bytes()
    args = [part.format(db=db, link=link) for part in command] + ["--db", str(db)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "choose another output file" in result.output
    assert db.read_bytes() == before


def test_a_query_written_for_every_named_query_runs(scored_db: Path) -> None:
    """Every query of queries/ runs through `fmae sql --query`, list parameters included."""
    examples = {"runs": '["cv"]', "slice": "city", "group_names": '["a", "b"]',
                "group_cities": '[["austin", "miami"], ["pittsburgh"]]', "scenarios": "null"}
    for name in sql.query_names():
        args = ["sql", "--query", name, "--db", str(scored_db), "--format", "json"]
        for parameter in sql.query_parameters(sql.load_query(name)):
            args += ["--param", f"{parameter}={examples[parameter]}"]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, (name, result.output)


def test_reingest_with_a_changed_future_rescores_stored_predictions(synth_dataset: Path, tmp_path: Path) -> None:
    import numpy as np

    from fmae_eval.predict.store import cv_predictions

    root = tmp_path / "data"
    shutil.copytree(synth_dataset / "val", root)
    db = tmp_path / "f.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(root), "--db", str(db), "--workers", "1"]).exit_code == 0
    assert runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"]).exit_code == 0
    with Database(db).reader() as con:
        before = dict(con.execute("select scenario_id, minFDE6 from scenario_metrics where run = 'cv'").fetchall())

    # move the focal track's future 5 m north in one scenario file, then re-ingest it
    scenario_dir = sorted(root.iterdir())[0]
    parquet = next(scenario_dir.glob("scenario_*.parquet"))
    table = pq.read_table(parquet)
    frame = table.to_pandas()
    focal = frame["track_id"] == frame["focal_track_id"]
    future = focal & (frame["timestep"] > constants.AV2_CURRENT_TIMESTEP_INDEX)
    frame.loc[future, "position_y"] += 5.0
    pq.write_table(pa.Table.from_pandas(frame, schema=table.schema, preserve_index=False), parquet)
    result = runner.invoke(app, ["ingest", "av2", str(scenario_dir), "--db", str(db), "--replace", "--workers", "1"])
    assert result.exit_code == 0, result.output

    with Database(db).reader() as con:
        after = dict(con.execute("select scenario_id, minFDE6 from scenario_metrics where run = 'cv'").fetchall())
        changed = scenario_dir.name
        # what a fresh run scores against the new ground truth
        fresh = cv_predictions(con, [changed])
        truth = con.execute("select x, y from focal_ground_truth where scenario_id = ?", [changed]).fetchall()[0]
    expected_fde = float(np.hypot(fresh.column("x")[0].as_py()[-1] - truth[0][-1],
                                  fresh.column("y")[0].as_py()[-1] - truth[1][-1]))
    assert after[changed] == pytest.approx(expected_fde, abs=1e-9)
    assert after[changed] != pytest.approx(before[changed], abs=1e-3)
    assert {k: v for k, v in after.items() if k != changed} == {k: v for k, v in before.items() if k != changed}


def test_a_database_of_an_older_fmae_is_brought_up_to_date_by_a_reader(scored_db: Path, tmp_path: Path) -> None:
    """A file made before the multi-agent migrations (025 on) opens read-only: the current views
    need their tables and columns, so the first reader applies the missing migrations, then reads."""
    db = _copy(scored_db, tmp_path)
    before_one_ground_truth_table(db)  # the ground-truth tables of that time (migration 040 is later)
    con = duckdb.connect(str(db))  # what such a file holds: no table or column of migration 025 on, nor views on them
    later = [r[0] for r in con.execute("select version from schema_version where version >= 25").fetchall()]
    assert later
    for (view,) in con.execute("select view_name from duckdb_views() where not internal").fetchall():
        con.execute(f"drop view {view}")
    for table in ("joint_predictions", "scored_ground_truth", "sweep_results", "scenario_features_multiagent"):
        con.execute(f"drop table if exists {table}")
    con.execute("alter table runs drop column task")
    con.execute("alter table feature_errors drop column task")
    con.execute("delete from schema_version where version >= 25")
    con.close()

    result = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv"])  # a read-only command
    assert result.exit_code == 0, result.output
    with Database(db).reader() as reader:
        versions = {r[0] for r in reader.execute("select version from schema_version").fetchall()}
        assert set(later) <= versions
        assert reader.execute("select distinct task from runs").fetchall() == [("single-agent",)]
        assert reader.execute("select count(*) from joint_scenario_metrics").fetchall() == [(0,)]


def test_an_empty_file_left_by_a_killed_first_writer_opens_for_reading(tmp_path: Path) -> None:
    """A writer killed before it created any table leaves an empty DuckDB file: a reader (fmae
    check after the kill) gets an up-to-date, empty fmae database rather than a view error."""
    db = tmp_path / "empty.duckdb"
    duckdb.connect(str(db)).close()
    result = runner.invoke(app, ["check", "--db", str(db)])
    assert result.exit_code == 0, result.output
    with Database(db).reader() as reader:
        assert {r[0] for r in reader.execute("select version from schema_version").fetchall()} == {
            m.version for m in sql.migrations()}
        assert reader.execute("select count(*) from scenarios").fetchall() == [(0,)]


def test_every_connection_is_opened_by_the_sandbox() -> None:
    """One way to open DuckDB (fmae_eval/database/sandbox.py, which turns replacement scans and
    extension autoloading off and closes what reads others' files): no other module calls
    duckdb.connect."""
    root = Path(__file__).resolve().parents[1]
    callers = []
    for path in sorted([*(root / "fmae_eval").rglob("*.py"), *(root / "trainers").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "connect"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "duckdb"):
                callers.append(str(path.relative_to(root)))
    assert set(callers) == {"fmae_eval/database/sandbox.py"}


def test_a_database_from_before_the_one_ground_truth_table_keeps_its_ground_truth_and_metrics(
        synthetic_datasets, tmp_path: Path) -> None:
    """Migration 040 moves the rows of the tables focal_ground_truth and scored_ground_truth into
    ground_truth: a file of that time (here with a scenario whose focal track has its future but
    a scored track lacks its last step: a focal row only) opens read-only with the same rows in
    both relations, the very table a fresh ingest writes, and the same metrics of both tasks by
    every slice."""
    from fmae_eval import api
    from fmae_eval.metrics import SLICES, compute_metrics
    from fmae_eval.tasks import TASKS
    from tests.consistency import assert_consistent
    from tests.helpers import approx_rows, ingest_into

    root = tmp_path / "scenarios"
    shutil.copytree(synthetic_datasets(flat=(12, 21)), root)
    parquet = next(sorted(root.iterdir())[0].glob("scenario_*.parquet"))
    frame = pq.read_table(parquet).to_pandas()
    scored_track = frame[frame.object_category == 2].track_id.iloc[0]
    pq.write_table(pa.Table.from_pandas(frame[~((frame.track_id == scored_track) & (frame.timestep == 109))],
                                        preserve_index=False), parquet)
    db = ingest_into(tmp_path / "fresh.duckdb", root)
    moved = [t for t in TASKS.values() if t.truth_table == "ground_truth"]  # the tasks whose rows 040 moved
    for task in moved:
        api.predict(db, f"cv-{task.name}", cv=True, task=task.name)
        api.predict(db, f"cv-{task.name}-val", cv=True, task=task.name)  # a second run: difficulty per run
    table = "select * from ground_truth order by scenario_id, track_id"
    relations = {t.ground_truth: f"select * from {t.ground_truth} order by scenario_id, track_id" for t in moved}

    def state(con: duckdb.DuckDBPyConnection) -> tuple[dict, dict]:
        rows = {name: con.sql(query).to_arrow_table() for name, query in relations.items()}
        metrics = {(task.name, by): compute_metrics(con, [f"cv-{task.name}", f"cv-{task.name}-val"], by,
                                                    task=task.name).to_pylist()
                   for task in moved for by in SLICES}
        return rows, metrics

    with Database(db).reader() as con:
        fresh = con.sql(table).to_arrow_table()
        rows, metrics = state(con)
        flags = con.execute("select count(*) filter (focal and not scored), count(*) filter (scored and not focal), "
                            "count(*) filter (focal and scored) from ground_truth").fetchall()[0]
    assert all(flags), flags  # a focal row only, scored rows only, rows of both
    assert all(metrics.values())

    old = _copy(db, tmp_path)
    before_one_ground_truth_table(old)
    with duckdb.connect(str(old), read_only=True) as raw:
        tables = {r[0] for r in raw.execute("select table_name from information_schema.tables").fetchall()}
    assert {"focal_ground_truth", "scored_ground_truth"} <= tables and "ground_truth" not in tables
    with Database(old).reader() as con:  # a reader brings it up to date first
        assert con.execute("select count(*) from schema_version where version = 40").fetchall() == [(1,)]
        assert con.sql(table).to_arrow_table() == fresh
        again_rows, again_metrics = state(con)
    assert again_rows == rows
    for key, expected in metrics.items():
        assert again_metrics[key] == approx_rows(expected), key
    assert_consistent(old)


def test_scoped_settings_are_restored_after_the_block_and_after_a_failure(tmp_path: Path) -> None:
    """`scoped_settings` (ingest's bulk settings, the features build's): each setting as it was once the block
    is left, normally or by an exception (which propagates unchanged)."""
    from fmae_eval.database.transaction import scoped_settings

    def current(con: duckdb.DuckDBPyConnection) -> tuple:
        return con.execute("select current_setting('max_vacuum_tasks'), current_setting('checkpoint_threshold')"
                           ).fetchall()[0]

    with Database(tmp_path / "s.duckdb").writer() as con:
        con.execute("set max_vacuum_tasks = 7")
        before = current(con)
        with scoped_settings(con, {"max_vacuum_tasks": "0", "checkpoint_threshold": "1KB"}):
            assert current(con) != before and current(con)[0] == 0
        assert current(con) == before
        with pytest.raises(ZeroDivisionError), scoped_settings(con, {"max_vacuum_tasks": "0"}):
            _ = 1 / 0
        assert current(con) == before
