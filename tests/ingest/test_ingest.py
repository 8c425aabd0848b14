"""Ingest behaviour on synthetic AV2 data: layouts, splits, idempotence, --replace, schema."""

from __future__ import annotations

from pathlib import Path

import duckdb
import numpy as np
from typer.testing import CliRunner

from fmae_eval import sql
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.database.schema import apply_schema

runner = CliRunner()


def _count(db: Path, sql: str) -> int:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql).fetchall()[0][0]
    finally:
        con.close()


def test_av2_root_takes_split_from_folder_names(synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert "8 ingested" in result.output
    con = connect(db, read_only=True)
    assert dict(con.execute("select split, count(*) from scenarios group by split").fetchall()) == {"train": 6, "val": 2}
    # every row of a scenario landed: per-scenario counts agree with the scenarios table
    mismatched = con.execute(
        "select count(*) from scenarios s where num_tracks != (select count(distinct track_id) from object_states o "
        "where o.scenario_id = s.scenario_id) or num_lane_segments != (select count(*) from lane_segments l "
        "where l.scenario_id = s.scenario_id)"
    ).fetchall()[0][0]
    assert mismatched == 0


def test_split_folder_and_scenario_folder_and_split_option(synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    one = sorted((synth_dataset / "train").iterdir())[0]
    assert runner.invoke(app, ["ingest", "av2", str(one), "--db", str(db), "--split", "mine"]).exit_code == 0
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db)]).exit_code == 0
    con = connect(db, read_only=True)
    assert dict(con.execute("select split, count(*) from scenarios group by split").fetchall()) == {"mine": 1, "val": 2}


def test_reingest_is_a_noop_unless_replace(synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    val = str(synth_dataset / "val")
    assert runner.invoke(app, ["ingest", "av2", val, "--db", str(db)]).exit_code == 0
    rows = _count(db, "select count(*) from object_states")
    first = _count(db, "select epoch_us(max(ingested_at)) from scenarios")
    result = runner.invoke(app, ["ingest", "av2", val, "--db", str(db)])
    assert result.exit_code == 0 and "2 already present" in result.output
    assert _count(db, "select count(*) from object_states") == rows
    assert _count(db, "select epoch_us(max(ingested_at)) from scenarios") == first
    result = runner.invoke(app, ["ingest", "av2", val, "--db", str(db), "--replace", "--split", "again"])
    assert result.exit_code == 0 and "2 ingested" in result.output
    assert _count(db, "select count(*) from object_states") == rows
    assert _count(db, "select count(*) from scenarios where split = 'again'") == 2


def test_parallel_readers_give_the_same_rows(tmp_path: Path) -> None:
    """Enough scenarios for several reader chunks, so that they go through the reader processes
    and the shared-memory hand-off; a bad scenario among them fails alone."""
    import os

    from fmae_eval.sources.av2.readers import READ_CHUNK
    from fmae_eval.synth import write_synthetic_dataset

    data = tmp_path / "data"
    write_synthetic_dataset(data, 2 * READ_CHUNK + 3, seed=5)
    broken = sorted(data.glob("*/log_map_archive_*.json"))[READ_CHUNK + 1]
    broken.write_text("{")
    serial, parallel = tmp_path / "s.duckdb", tmp_path / "p.duckdb"
    # this process's spill folders only (named by its pid): other processes (xdist workers) ingest too
    spill_dirs_before = set(Path("/dev/shm").glob(f"fmae-ingest-{os.getpid()}-*")) if Path("/dev/shm").is_dir() else set()
    for db, workers in ((serial, "1"), (parallel, "2")):
        result = runner.invoke(app, ["ingest", "av2", str(data), "--db", str(db), "--workers", workers, "--batch-size", "20"])
        assert result.exit_code == 1 and f"{2 * READ_CHUNK + 2} ingested" in result.output, result.output
        assert _count(db, "select count(*) from ingest_errors where stage = 'read_map'") == 1
    if Path("/dev/shm").is_dir():
        assert set(Path("/dev/shm").glob(f"fmae-ingest-{os.getpid()}-*")) == spill_dirs_before
    con = duckdb.connect()
    con.execute(f"attach '{serial}' as s (read_only)")
    con.execute(f"attach '{parallel}' as p (read_only)")
    for table, columns in [("object_states", "*"), ("lane_segments", "*")]:
        diff = con.execute(
            f"select count(*) from ((select {columns} from s.{table} except all select {columns} from p.{table}) "
            f"union all (select {columns} from p.{table} except all select {columns} from s.{table}))"
        ).fetchall()[0][0]
        assert diff == 0, table


def test_schema_applies_once_and_records_versions(tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    connect(db).close()
    con = connect(db)
    versions = [r[0] for r in con.execute("select version from schema_version order by version").fetchall()]
    assert versions == [f.version for f in sql.migrations()]
    assert apply_schema(con) == []
    tables = {r[0] for r in con.execute("select table_name from information_schema.tables").fetchall()}
    assert {"scenarios", "object_states", "lane_segments", "ingest_errors", "schema_version"} <= tables


def test_chunk_tables_equal_one_scenario_at_a_time(synth_dataset: Path) -> None:
    """Readers build tables once per chunk of scenarios; the rows are those of each scenario alone."""
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.sources.av2.scenario import read_av2_chunk, read_av2_scenario

    sources = discover_av2([synth_dataset])
    batch, failures = read_av2_chunk(sources)
    assert failures == [] and len(batch) == len(sources)
    for source, part in zip(sources, batch.split()):
        alone = read_av2_scenario(source)
        assert part.scenario == alone.scenario
        assert part.object_states.to_pylist() == alone.object_states.to_pylist()
        # centerlines are resampled for all the chunk's lanes at once: padding to a longer
        # boundary may regroup a floating-point sum, so they agree to rounding, not bit for bit
        geometry = ["centerline_x", "centerline_y", "centerline_z", "lane_width_m"]
        assert part.lane_segments.drop_columns(geometry).to_pylist() == alone.lane_segments.drop_columns(geometry).to_pylist()
        for column in geometry:
            got = np.array(part.lane_segments.column(column).to_pylist())
            want = np.array(alone.lane_segments.column(column).to_pylist())
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_full_shared_memory_falls_back_to_pickling(tmp_path: Path, monkeypatch) -> None:
    """A reader that cannot write its chunk files (a small /dev/shm in a container) sends the
    chunk back pickled instead: same rows, nothing left behind."""
    from fmae_eval.ingest import loop as run
    from fmae_eval.sources.av2 import ingest as av2_ingest
    from fmae_eval.sources.av2 import readers
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.synth import write_synthetic_dataset

    data = tmp_path / "data"
    write_synthetic_dataset(data, readers.READ_CHUNK + 4, seed=9)
    sources = discover_av2([data])

    def no_space(table, path):
        Path(path).write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    expected = connect(tmp_path / "a.duckdb")
    assert av2_ingest.ingest_av2(expected, sources, run.IngestConfig(workers=1)).ingested == len(sources)
    monkeypatch.setattr(readers, "_write_ipc", no_space)  # inherited by the forked readers
    con = connect(tmp_path / "b.duckdb")
    summary = av2_ingest.ingest_av2(con, sources, run.IngestConfig(workers=2))
    assert summary.ingested == len(sources) and summary.failed == 0
    for table in ("object_states", "lane_segments"):
        got = con.execute(f"select * from {table} order by all").fetchall()
        assert got == expected.execute(f"select * from {table} order by all").fetchall()


def test_spill_folder_avoids_a_small_shared_memory(tmp_path: Path, monkeypatch) -> None:
    from fmae_eval.sources.av2 import readers

    with readers._spill_folder(shm=tmp_path) as folder:
        assert Path(folder).parent == tmp_path
    monkeypatch.setattr(readers, "SHM_MIN_FREE_BYTES", 2**62)
    with readers._spill_folder(shm=tmp_path) as folder:
        assert Path(folder).parent != tmp_path
