"""Sharded ingest (`fmae ingest av2 ... --shard I/N`) and `fmae merge`: the merged database equals one ingest of everything."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.shard import Shard, parse_shard
from tests.consistency import assert_consistent
from tests.helpers import approx_rows, message_lines

runner = CliRunner()
SHARDS = 3


def _ingest(data: Path, db: Path, *extra: str) -> None:
    result = runner.invoke(app, ["ingest", "av2", str(data), "--db", str(db), "--workers", "1", *extra])
    assert result.exit_code == 0, result.output


def _query(db: Path, sql: str) -> list[tuple]:
    with Database(db).reader() as con:
        return con.execute(sql).fetchall()


TABLES = {
    "scenarios": "select * exclude (ingested_at, source_uri, map_uri) from scenarios order by scenario_id",
    "object_states": "select scenario_id, count(*), sum(position_x), sum(timestep), min(track_id) from object_states "
                     "group by 1 order by 1",
    "lane_segments": "select scenario_id, count(*), sum(list_sum(centerline_x)) from lane_segments group by 1 order by 1",
    "focal_ground_truth": "select * from focal_ground_truth order by scenario_id",
    "scored_ground_truth": "select * from scored_ground_truth order by scenario_id, track_id",
}


@pytest.fixture(scope="module")
def sharded(synthetic_datasets, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[Path]]:
    """(data, whole database, shard databases): 12 scenarios ingested at once and in 3 shards."""
    data = synthetic_datasets(flat=(12, 31))
    folder = tmp_path_factory.mktemp("merge")
    whole = folder / "whole.duckdb"
    _ingest(data, whole)
    parts = [folder / f"part-{i}.duckdb" for i in range(SHARDS)]
    for i, part in enumerate(parts):
        _ingest(data, part, "--shard", f"{i}/{SHARDS}")
    return data, whole, parts


def test_shards_split_the_inputs_by_scenario_id(sharded) -> None:
    _, whole, parts = sharded
    everything = {r[0] for r in _query(whole, "select scenario_id from scenarios")}
    seen: set[str] = set()
    for i, part in enumerate(parts):
        ids = {r[0] for r in _query(part, "select scenario_id from scenarios")}
        assert ids == {s for s in everything if s in Shard(i, SHARDS)}
        assert not ids & seen
        seen |= ids
    assert seen == everything and all(_query(p, "select count(*) from scenarios")[0][0] for p in parts)


def test_bad_shards_are_refused() -> None:
    for text in ("3/3", "1", "a/b", "0/0", "-1/2"):
        with pytest.raises(FmaeError, match="--shard"):
            parse_shard(text)
    result = runner.invoke(app, ["ingest", "av2", ".", "--db", "x.duckdb", "--shard", "2/2"])
    assert result.exit_code == 2 and "need 0 <= I < N" in result.output


def test_merged_shards_equal_one_ingest(sharded, tmp_path: Path) -> None:
    _, whole, parts = sharded
    copies = []
    for part in parts:  # the module's parts stay as they are
        copy = tmp_path / part.name
        copy.write_bytes(part.read_bytes())
        copies.append(copy)
    with Database(copies[0]).writer() as con:  # a part with features and an error row: both come along
        from fmae_eval.features.cache import build_features

        assert build_features(con).failed == 0
        con.execute("insert into ingest_errors (source_uri, scenario_id, stage, error, \"at\") "
                    "values ('/bad.parquet', null, 'read_tracks', 'broken', current_timestamp)")
    merged = tmp_path / "all.duckdb"
    result = runner.invoke(app, ["merge", *map(str, copies), "--db", str(merged)])
    assert result.exit_code == 0, result.output
    assert "12 scenarios merged from 3 part(s)" in result.output
    for table, sql in TABLES.items():
        expected = _query(whole, sql)  # sums over floats: equal to the last bits, not exactly
        assert _query(merged, sql) == (approx_rows(expected) if "sum(" in sql else expected), table
    assert _query(merged, "select source_uri, stage from ingest_errors") == [("/bad.parquet", "read_tracks")]
    features = _query(copies[0], "select count(*) from scenario_features")[0][0]
    assert features > 0 and _query(merged, "select count(*) from scenario_features")[0][0] == features
    with Database(merged).reader() as con:
        from fmae_eval.features.cache import feature_status

        assert feature_status(con).current == features  # ingested_at came along, so the features are current
    assert_consistent(merged)

    again = runner.invoke(app, ["merge", *map(str, copies), "--db", str(merged)])
    assert again.exit_code == 0 and again.output.count("already merged") == 3, again.output
    assert _query(merged, "select count(*) from scenarios") == [(12,)]


def test_a_part_with_scenarios_already_merged_is_refused_whole(sharded, tmp_path: Path) -> None:
    data, _, parts = sharded
    merged = tmp_path / "all.duckdb"
    assert runner.invoke(app, ["merge", str(parts[0]), str(parts[1]), "--db", str(merged)]).exit_code == 0
    overlapping = tmp_path / "overlap.duckdb"
    _ingest(data, overlapping, "--shard", f"1/{SHARDS}")  # shard 1 again, a new ingest
    before = _query(merged, "select count(*) from object_states")
    result = runner.invoke(app, ["merge", str(overlapping), str(parts[2]), "--db", str(merged)])
    assert result.exit_code == 1, result.output
    refused = [line for line in message_lines(result.output) if line.startswith("refused")]
    assert len(refused) == 1 and str(overlapping) in refused[0] and "already in" in refused[0]
    assert f"{str(parts[2])}: merged" in result.output  # the other part still lands
    total = _query(parts[2], "select count(*) from object_states")[0][0]
    assert _query(merged, "select count(*) from object_states") == [(before[0][0] + total,)]
    assert_consistent(merged)


def test_merge_refuses_the_target_as_a_part(sharded, tmp_path: Path) -> None:
    _, _, parts = sharded
    result = runner.invoke(app, ["merge", str(parts[0]), "--db", str(parts[0])])
    assert result.exit_code == 2 and "is the target database" in result.output, result.output


def test_runs_of_either_task_stay_with_their_part(sharded, tmp_path: Path) -> None:
    _, whole, parts = sharded
    copy = tmp_path / parts[0].name
    copy.write_bytes(parts[0].read_bytes())
    for task in ("single-agent", "multi-agent"):
        result = runner.invoke(app, ["predict", "--db", str(copy), "--run", f"cv-{task}", "--model", "cv",
                                     "--task", task])
        assert result.exit_code == 0, result.output
    merged = tmp_path / "all.duckdb"
    result = runner.invoke(app, ["merge", str(copy), *map(str, parts[1:]), "--db", str(merged)])
    assert result.exit_code == 0, result.output
    assert "not merged: joint_predictions, predictions, runs" in result.output
    for table in ("runs", "predictions", "joint_predictions"):
        assert _query(merged, f"select count(*) from {table}") == [(0,)], table
    assert _query(merged, TABLES["scored_ground_truth"]) == _query(whole, TABLES["scored_ground_truth"])
    assert_consistent(merged)


def test_a_parts_views_read_no_file_of_the_merging_machine(sharded, tmp_path: Path) -> None:
    """A part is someone else's file: the merge's connection reads nothing but the target and the
    parts, so a part whose schema_version is a view over a local file is refused, with one line."""
    import duckdb

    _, _, parts = sharded
    secret = tmp_path / "secret.csv"
    with Database(parts[0]).reader() as con:
        versions = [r[0] for r in con.execute("select version from schema_version order by 1").fetchall()]
    secret.write_text("version\n" + "".join(f"{v}\n" for v in versions))
    hostile = tmp_path / "part.duckdb"
    hostile.write_bytes(parts[0].read_bytes())
    con = duckdb.connect(str(hostile))
    con.execute("drop table schema_version")
    con.execute(f"create view schema_version as select version from read_csv('{secret}')")
    con.close()
    merged = tmp_path / "all.duckdb"
    result = runner.invoke(app, ["merge", str(hostile), "--db", str(merged)])
    assert result.exit_code == 1, result.output
    assert message_lines(result.output)[0] == (f"refused {hostile}: refused, reading it failed (Permission Error: "
                                            f"Cannot access file \"{secret}\" - file system operations are disabled "
                                            "by configuration); nothing of it was merged")
    assert _query(merged, "select count(*) from scenarios") == [(0,)]


def test_a_part_of_a_newer_fmae_suggests_what_works(sharded, tmp_path: Path) -> None:
    """Issue 22 #20: the refusal of a newer part suggested `fmae sql --write ... --db PART`, which this
    fmae then refuses too (a newer file); it now says to upgrade fmae."""
    import shutil

    _, _, parts = sharded
    newer = tmp_path / "newer.duckdb"
    shutil.copyfile(parts[0], newer)
    with Database(newer).writer() as con:
        con.execute("insert into schema_version values (9999, 'from the future', now())")
    merged = tmp_path / "all.duckdb"
    result = runner.invoke(app, ["merge", str(newer), "--db", str(merged)])
    assert result.exit_code != 0
    line = [m for m in message_lines(result.output) if str(newer) in m]
    assert len(line) == 1 and "made by a newer fmae (schema version 9999" in line[0], result.output
    assert "upgrade fmae, then run the same merge" in line[0] and "fmae sql --write" not in line[0]
    suggested = runner.invoke(app, ["sql", "--write", "select 1", "--db", str(newer)])
    assert suggested.exit_code == 2 and "made by a newer fmae" in suggested.output  # why it is not suggested

    assert_consistent(merged)


def test_a_part_holding_implausible_values_is_refused(sharded, tmp_path: Path) -> None:
    """A merge copies tables without the ingest writer, so what the writer refuses (a position
    1e300 m away) is vetted with fmae check's plausibility checks: the part is refused by name."""
    import shutil

    _, _, parts = sharded
    hostile = tmp_path / "far.duckdb"
    shutil.copyfile(parts[0], hostile)
    with Database(hostile).writer() as con:
        con.execute("update object_states set position_x = 1e300 "
                    "where scenario_id = (select min(scenario_id) from object_states)")
    merged = tmp_path / "all.duckdb"
    result = runner.invoke(app, ["merge", str(hostile), "--db", str(merged)])
    assert result.exit_code == 1, result.output
    (line,) = [m for m in message_lines(result.output) if str(hostile) in m]
    assert line.startswith(f"refused {hostile}: refused, it holds values fmae does not store (coordinates_in_bound:")
    assert _query(merged, "select count(*) from scenarios") == [(0,)]
    assert_consistent(merged)
