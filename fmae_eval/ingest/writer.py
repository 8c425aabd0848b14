"""Writing ingested scenarios into DuckDB in batches, each scenario whole or not at all."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable

import duckdb
import pyarrow as pa

from fmae_eval import sql
from fmae_eval.ingest.tables import IngestFailure, TableBatch
from fmae_eval.predict.store import rescore_predictions

SCENARIO_COLUMNS: tuple[str, ...] = (
    "scenario_id",
    "split",
    "city",
    "focal_track_id",
    "source",
    "source_uri",
    "map_uri",
    "num_timesteps",
    "num_tracks",
    "num_lane_segments",
    "start_timestamp_ns",
    "end_timestamp_ns",
)
CHILD_TABLES: tuple[str, ...] = ("object_states", "lane_segments", "focal_ground_truth")

def existing_scenario_ids(con: duckdb.DuckDBPyConnection, scenario_ids: Iterable[str]) -> set[str]:
    # a list parameter, not a registered Arrow table: the first Arrow scan makes DuckDB import
    # pandas, which ingest does in the background meanwhile
    rows = con.execute(
        "select scenario_id from scenarios where scenario_id in (select unnest($ids))",
        {"ids": list(scenario_ids)},
    ).fetchall()
    return {r[0] for r in rows}


def record_failures(con: duckdb.DuckDBPyConnection, failures: list[IngestFailure]) -> None:
    if not failures:
        return
    now = dt.datetime.now()
    con.executemany(
        'insert into ingest_errors (source_uri, scenario_id, stage, error, "at") values (?, ?, ?, ?, ?)',
        [[f.source_uri, f.scenario_id, f.stage, f.error, now] for f in failures],
    )


def _insert(con: duckdb.DuckDBPyConnection, batch: TableBatch, replace: bool) -> None:
    now = dt.datetime.now()
    scenarios = pa.table(
        {c: [s[c] for s in batch.scenarios] for c in SCENARIO_COLUMNS}
        | {"ingested_at": pa.array([now] * len(batch), pa.timestamp("us"))}
    )
    children = {"object_states": batch.object_states, "lane_segments": batch.lane_segments}
    con.execute("begin transaction")
    try:
        con.register("_fmae_scenarios", scenarios)
        if replace:
            for table in (*CHILD_TABLES, "scenarios"):
                con.execute(
                    f"delete from {table} where scenario_id in (select scenario_id from _fmae_scenarios)"
                )
        columns = ", ".join(scenarios.column_names)
        con.execute(f"insert into scenarios ({columns}) select {columns} from _fmae_scenarios")
        for table, rows in children.items():
            name = f"_fmae_{table}"
            con.register(name, rows)
            columns = ", ".join(rows.column_names)
            con.execute(f"insert into {table} ({columns}) select {columns} from {name}")
        con.execute(sql.internal("focal_ground_truth"))
        if replace:
            rescore_predictions(con, "_fmae_scenarios")
        con.execute("commit")
    except BaseException:
        con.execute("rollback")
        raise
    finally:
        for name in ("_fmae_scenarios", *(f"_fmae_{t}" for t in children)):
            try:
                con.unregister(name)
            except duckdb.Error:
                pass


def write_batch(con: duckdb.DuckDBPyConnection, batch: TableBatch, replace: bool) -> list[IngestFailure]:
    """Inserts a batch in one transaction; if that fails, retries scenario by scenario.

    Returns the scenarios that could not be written (recorded by the caller), so one bad
    scenario never costs the rest of the batch and none is ever half written.
    """
    if not len(batch):
        return []
    try:
        _insert(con, batch, replace)
        return []
    except duckdb.Error:
        pass
    failures = []
    for scenario in batch.split():
        try:
            _insert(con, TableBatch.of([scenario]), replace)
        except duckdb.Error as exc:
            reason = str(exc).strip().splitlines()[0]
            failures.append(IngestFailure(scenario.scenario["source_uri"], scenario.scenario_id, "write", reason))
    return failures
