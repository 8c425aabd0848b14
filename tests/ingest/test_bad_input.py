"""Every kind of bad input: a one-line reason in ingest_errors, exit code 1, nothing half written."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.errors import FmaeError
from tests.consistency import assert_consistent

runner = CliRunner()


def _parquet(scenario_dir: Path) -> Path:
    return next(scenario_dir.glob("scenario_*.parquet"))


def _map(scenario_dir: Path) -> Path:
    return next(scenario_dir.glob("log_map_archive_*.json"))


def _rewrite(scenario_dir: Path, change: Callable[[pa.Table], pa.Table]) -> None:
    path = _parquet(scenario_dir)
    pq.write_table(change(pq.read_table(path)), path)


def _focal(table: pa.Table) -> str:
    return table.column("focal_track_id")[0].as_py()


def truncated_parquet(d: Path) -> None:
    data = _parquet(d).read_bytes()
    _parquet(d).write_bytes(data[: len(data) // 2])


def foreign_parquet(d: Path) -> None:
    _parquet(d).write_bytes(b"this is not a parquet file\n" * 10)


def missing_map(d: Path) -> None:
    _map(d).unlink()


def malformed_map_json(d: Path) -> None:
    text = _map(d).read_text()
    _map(d).write_text(text[: len(text) // 2])


def map_without_boundaries(d: Path) -> None:
    raw = json.loads(_map(d).read_text())
    lane = next(iter(raw["lane_segments"].values()))
    del lane["left_lane_boundary"]
    _map(d).write_text(json.dumps(raw))


def map_with_empty_boundary(d: Path) -> None:
    raw = json.loads(_map(d).read_text())
    next(iter(raw["lane_segments"].values()))["right_lane_boundary"] = []
    _map(d).write_text(json.dumps(raw))


def map_with_repeated_lane_id(d: Path) -> None:
    raw = json.loads(_map(d).read_text())
    first, second = list(raw["lane_segments"].values())[:2]
    second["id"] = first["id"]
    _map(d).write_text(json.dumps(raw))


def map_with_non_finite_waypoint(d: Path) -> None:
    raw = json.loads(_map(d).read_text())
    list(raw["lane_segments"].values())[-1]["left_lane_boundary"][-1]["y"] = 1e300
    _map(d).write_text(json.dumps(raw).replace("1e+300", "1e999"))  # a number that overflows a double


def map_with_wrong_field_type(d: Path) -> None:
    raw = json.loads(_map(d).read_text())
    next(iter(raw["lane_segments"].values()))["lane_type"] = 5
    _map(d).write_text(json.dumps(raw))


def map_with_waypoint_without_z(d: Path) -> None:
    raw = json.loads(_map(d).read_text())
    del list(raw["lane_segments"].values())[1]["left_lane_boundary"][0]["z"]
    _map(d).write_text(json.dumps(raw))


def missing_columns(d: Path) -> None:
    _rewrite(d, lambda t: t.drop_columns(["position_x"]))


def no_focal_track(d: Path) -> None:
    _rewrite(d, lambda t: t.filter(pc.not_equal(t.column("track_id"), _focal(t))))


def focal_unobserved_at_current_step(d: Path) -> None:
    def change(t: pa.Table) -> pa.Table:
        is_focal_now = pc.and_(pc.equal(t.column("track_id"), _focal(t)), pc.equal(t.column("timestep"), 49))
        return t.filter(pc.invert(is_focal_now))

    _rewrite(d, change)


def non_finite_position(d: Path) -> None:
    def change(t: pa.Table) -> pa.Table:
        values = t.column("position_y").to_pylist()
        values[3] = float("nan")
        index = t.column_names.index("position_y")
        return t.set_column(index, "position_y", pa.array(values, pa.float64()))

    _rewrite(d, change)


def null_timestep(d: Path) -> None:
    def change(t: pa.Table) -> pa.Table:
        values = t.column("timestep").to_pylist()
        values[7] = None
        return t.set_column(t.column_names.index("timestep"), "timestep", pa.array(values, pa.int64()))

    _rewrite(d, change)


def duplicate_rows(d: Path) -> None:
    _rewrite(d, lambda t: pa.concat_tables([t, t.slice(5, 1)]))


def timestep_beyond_smallint(d: Path) -> None:
    """object_states.timestep is a smallint: 40000 would be stored as -25536."""
    def change(t: pa.Table) -> pa.Table:
        values = t.column("timestep").to_pylist()
        late = max(range(len(values)), key=lambda i: values[i])  # the last step of some track
        values[late] = 40_000
        return t.set_column(t.column_names.index("timestep"), "timestep", pa.array(values, pa.int64()))

    _rewrite(d, change)


def timestamp_beyond_bigint(d: Path) -> None:
    def change(t: pa.Table) -> pa.Table:
        values = pa.array([2**63 + 5] * t.num_rows, pa.uint64())
        if "start_timestamp" in t.column_names:
            return t.set_column(t.column_names.index("start_timestamp"), "start_timestamp", values)
        return t.append_column("start_timestamp", values)

    _rewrite(d, change)


def _first_lane_of(d: Path) -> tuple[dict, dict]:
    raw = json.loads(_map(d).read_text())
    return raw, next(iter(raw["lane_segments"].values()))


def lane_id_beyond_bigint(d: Path) -> None:
    text = _map(d).read_text()
    _, lane = _first_lane_of(d)
    _map(d).write_text(text.replace(str(lane["id"]), str(2**63 + 5)))  # its id, and where others name it


def lane_of_single_waypoints(d: Path) -> None:
    raw, lane = _first_lane_of(d)
    lane["left_lane_boundary"] = lane["left_lane_boundary"][:1]
    lane["right_lane_boundary"] = lane["right_lane_boundary"][:1]
    _map(d).write_text(json.dumps(raw))


def lane_with_coinciding_waypoints(d: Path) -> None:
    """A boundary whose waypoints are all one point: av2's interpolation gives a NaN centerline."""
    raw, lane = _first_lane_of(d)
    point = lane["left_lane_boundary"][0]
    lane["left_lane_boundary"] = [dict(point) for _ in lane["left_lane_boundary"]]
    _map(d).write_text(json.dumps(raw))


CASES = [
    (truncated_parquet, "read_tracks", "unreadable parquet"),
    (foreign_parquet, "read_tracks", "unreadable parquet"),
    (missing_map, "read_map", "no log_map_archive_"),
    (malformed_map_json, "read_map", "malformed map"),
    (map_without_boundaries, "read_map", "lacks left_lane_boundary"),
    (map_with_empty_boundary, "read_map", "has an empty right_lane_boundary"),
    (map_with_repeated_lane_id, "read_map", "repeated lane segment ids"),
    (map_with_non_finite_waypoint, "read_map", "Number out of range"),
    (map_with_wrong_field_type, "read_map", "Expected `str`, got `int`"),
    (map_with_waypoint_without_z, "read_map", "left_lane_boundary needs x, y, z waypoints"),
    (missing_columns, "validate", "missing columns position_x"),
    (no_focal_track, "validate", "no rows for focal track"),
    (focal_unobserved_at_current_step, "validate", "no row at the current timestep 49"),
    (non_finite_position, "validate", "non-finite position_y"),
    (duplicate_rows, "validate", "duplicate (track, timestep) rows"),
    (null_timestep, "validate", "null values in columns timestep"),
    (timestep_beyond_smallint, "validate", "timestep: value 40000 (row "),
    (timestamp_beyond_bigint, "validate", f"start_timestamp_ns: value {2**63 + 5} (row 0) does not fit bigint"),
    (lane_id_beyond_bigint, "validate", f"lane_segments.lane_id: value {2**63 + 5} (row 0) does not fit bigint"),
    (lane_of_single_waypoints, "validate", "is degenerate (both boundaries are single waypoints"),
    (lane_with_coinciding_waypoints, "validate", "is degenerate (boundary waypoints coincide"),
]
IN_MAP = {"read_map", "lane_id_beyond_bigint", "lane_of_single_waypoints", "lane_with_coinciding_waypoints"}


@pytest.mark.parametrize("corrupt, stage, reason", CASES, ids=[c[0].__name__ for c in CASES])
def test_bad_scenario_is_recorded_and_skipped(corrupt, stage, reason, scenario_copy, synth_dataset, tmp_path) -> None:
    bad_dir, bad_id = scenario_copy("bad")
    corrupt(bad_dir)
    good_dir = synth_dataset / "val"
    db = tmp_path / "fmae.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(bad_dir), str(good_dir), "--db", str(db)])
    assert result.exit_code == 1, result.output
    assert "1 failed" in result.output
    con = connect(db, read_only=True)
    errors = con.execute('select source_uri, scenario_id, stage, error from ingest_errors').fetchall()
    assert len(errors) == 1
    uri, scenario_id, got_stage, error = errors[0]
    assert scenario_id == bad_id and got_stage == stage
    assert reason in error and "\n" not in error
    assert Path(uri).parent == bad_dir.absolute()
    in_map = bool({stage, corrupt.__name__} & IN_MAP) and corrupt is not missing_map  # no map: its parquet
    assert Path(uri).suffix == (".json" if in_map else ".parquet")
    for table in ("scenarios", "object_states", "lane_segments"):
        assert con.execute(f"select count(*) from {table} where scenario_id = ?", [bad_id]).fetchall()[0][0] == 0
    assert con.execute("select count(*) from scenarios").fetchall()[0][0] == 2


def test_empty_folder_says_what_layout_is_expected(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    result = runner.invoke(app, ["ingest", "av2", str(tmp_path / "empty"), "--db", str(tmp_path / "x.duckdb")])
    assert result.exit_code == 2
    assert "no scenario_<id>.parquet found" in result.output and "train/ val/ test/" in result.output
    assert not (tmp_path / "x.duckdb").exists()


def test_file_that_is_not_duckdb(tmp_path: Path, synth_dataset: Path) -> None:
    db = tmp_path / "notes.duckdb"
    db.write_text("shopping list\n" * 100)
    result = runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db)])
    assert result.exit_code == 2
    assert "not a DuckDB database file" in result.output
    assert db.read_text() == "shopping list\n" * 100
    with pytest.raises(FmaeError, match="not a DuckDB database file"):
        connect(db, read_only=True)


def test_database_locked_by_another_process(tmp_path: Path, synth_dataset: Path) -> None:
    db = tmp_path / "busy.duckdb"
    connect(db).close()
    holder = subprocess.Popen(
        [sys.executable, "-c", f"import duckdb, time; c = duckdb.connect({str(db)!r}); print('ready', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "ready"
        result = runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db)])
        assert result.exit_code == 2
        assert "locked by another process" in result.output
        assert f"PID {holder.pid}" in result.output
    finally:
        holder.kill()
        holder.wait()


def test_write_failure_rolls_back_only_that_scenario(tmp_path: Path, synth_dataset: Path) -> None:
    """A scenario whose rows the database rejects is recorded as a write failure; the batch's others land."""
    from fmae_eval.ingest.tables import ScenarioTables, TableBatch
    from fmae_eval.ingest.writer import write_batch
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.sources.av2.scenario import read_av2_scenario

    con = connect(tmp_path / "w.duckdb")
    tables = [read_av2_scenario(s) for s in discover_av2([synth_dataset / "train"])[:3]]
    broken = tables[1]
    lanes = broken.lane_segments
    index = lanes.column_names.index("lane_type")
    nulls = pa.array([None] * lanes.num_rows, pa.string())
    tables[1] = ScenarioTables(broken.scenario_id, broken.scenario, broken.object_states,
                               lanes.set_column(index, "lane_type", nulls))
    failures = write_batch(con, TableBatch.of(tables), replace=False)
    assert [(f.scenario_id, f.stage) for f in failures] == [(broken.scenario_id, "write")]
    ids = {r[0] for r in con.execute("select scenario_id from scenarios").fetchall()}
    assert ids == {tables[0].scenario_id, tables[2].scenario_id}
    assert con.execute("select count(*) from object_states where scenario_id = ?", [broken.scenario_id]).fetchall() == [(0,)]


def test_same_scenario_twice_in_one_run(scenario_copy, tmp_path: Path) -> None:
    first, scenario_id = scenario_copy("a")
    second = tmp_path / "b" / scenario_id
    shutil.copytree(first, second)
    result = runner.invoke(app, ["ingest", "av2", str(first.parent), str(second.parent), "--db", str(tmp_path / "d.duckdb")])
    assert result.exit_code == 1
    con = connect(tmp_path / "d.duckdb", read_only=True)
    assert con.execute("select stage from ingest_errors").fetchall() == [("discover",)]
    assert con.execute("select count(*) from scenarios").fetchall() == [(1,)]


def test_memory_limit_that_is_not_a_size(tmp_path: Path, synth_dataset: Path) -> None:
    db = tmp_path / "m.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db), "--memory-limit", "1; drop table x"])
    assert result.exit_code == 2
    assert "is not a size such as 128MB" in result.output
    assert not db.exists()


def test_reader_process_that_dies(tmp_path: Path, monkeypatch) -> None:
    """A reader killed mid-run (say by the OOM killer) stops the run with a one-line error; only
    whole committed batches are in the database and no spill folder is left behind."""
    import os

    from fmae_eval.sources.av2 import readers
    from fmae_eval.synth import write_synthetic_dataset

    data = tmp_path / "data"
    write_synthetic_dataset(data, 3 * readers.READ_CHUNK, seed=3)
    doomed = sorted(p.name for p in data.iterdir())[2 * readers.READ_CHUNK]
    read_chunk = readers.read_av2_chunk

    def dies_on_doomed(sources):
        if any(s.scenario_id == doomed for s in sources):
            os._exit(9)  # as a killed process would: no exception, no cleanup
        return read_chunk(sources)

    monkeypatch.setattr(readers, "read_av2_chunk", dies_on_doomed)  # inherited by the forked readers
    # this process's spill folders only (named by its pid): other processes (xdist workers) ingest too
    spill_dirs_before = set(Path("/dev/shm").glob(f"fmae-ingest-{os.getpid()}-*")) if Path("/dev/shm").is_dir() else set()
    db = tmp_path / "d.duckdb"
    args = ["ingest", "av2", str(data), "--db", str(db), "--workers", "2", "--batch-size", str(readers.READ_CHUNK)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "a reader process died" in result.output and "run the same command again" in result.output
    con = connect(db, read_only=True)
    scenarios = con.execute("select count(*) from scenarios").fetchall()[0][0]
    assert scenarios % readers.READ_CHUNK == 0 and scenarios < 3 * readers.READ_CHUNK
    whole = con.execute(
        "select count(*) from scenarios s where num_lane_segments = "
        "(select count(*) from lane_segments l where l.scenario_id = s.scenario_id) and "
        "(select count(*) from object_states o where o.scenario_id = s.scenario_id) > 0"
    ).fetchall()[0][0]
    assert whole == scenarios
    con.close()
    if Path("/dev/shm").is_dir():
        assert set(Path("/dev/shm").glob(f"fmae-ingest-{os.getpid()}-*")) == spill_dirs_before


def test_degenerate_lane_that_the_lane_query_never_selects_is_kept(scenario_copy, tmp_path: Path) -> None:
    """Both boundaries start with a repeated waypoint: av2's centerline has a NaN point, but av2's
    lane query (and so the paper's code and fmae features) never selects the lane, so the
    scenario is well defined and kept, with finite features."""
    import numpy as np
    import torch

    from fmae_eval.features import extract_features

    d, scenario_id = scenario_copy("kept")
    raw, lane = _first_lane_of(d)
    for side in ("left_lane_boundary", "right_lane_boundary"):
        lane[side].insert(0, dict(lane[side][0]))
    _map(d).write_text(json.dumps(raw))
    db = tmp_path / "k.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(d), "--db", str(db)])
    assert result.exit_code == 0, result.output
    con = connect(db, read_only=True)
    centerline = con.execute("select centerline_x from lane_segments where lane_id = ?", [lane["id"]]).fetchall()[0][0]
    assert np.isnan(centerline[0])  # stored as av2 computes it
    sample = extract_features(con, [scenario_id])[0]
    floats = [v for v in sample.values() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    assert floats and all(torch.isfinite(v).all() for v in floats)
    con.close()
    assert_consistent(db)  # a NaN centerline point is within the bound check's meaning (fmae check agrees)
