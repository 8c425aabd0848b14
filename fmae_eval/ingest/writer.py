"""Writing ingested scenarios into DuckDB in batches, each scenario whole or not at all.

A scenario is written only when it is plausible (fmae_eval/ingest/validation.py: finite values,
coordinates within MAX_ABS_COORDINATE_M, timesteps 0..n-1), whichever source read it; the others
are failures of stage "validate". A write that fails because of one scenario's rows (a constraint, a value the table refuses)
fails that scenario alone. A write that fails because of the database or its disk (an I/O
error, a full disk, a database DuckDB has invalidated) raises `DatabaseWriteFailed`: no
scenario is to blame, and every later write would fail the same way.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable

import duckdb
import pyarrow as pa

from fmae_eval import sql
from fmae_eval.database.transaction import registered, transaction
from fmae_eval.failures import IngestFailure, is_storage_failure, storage_failure
from fmae_eval.ingest.steps import AV2_STEPS, StepLayout
from fmae_eval.ingest.tables import TableBatch, scenarios_table
from fmae_eval.ingest.validation import implausible_scenarios
from fmae_eval.narrow import OutOfRange
from fmae_eval.scoring import rescore_predictions
from fmae_eval.tasks import TASKS

TRUTH_TABLES: tuple[str, ...] = tuple(dict.fromkeys(t.truth_table for t in TASKS.values()))
"""Every task's ground-truth table (Task.truth_table): ground_truth, womd_ground_truth."""
CHILD_TABLES: tuple[str, ...] = ("object_states", "lane_segments", "drivable_areas", *TRUTH_TABLES)


def truth_writes(steps: StepLayout) -> list[tuple[str, str]]:
    """(table, sql/internal/ fragment) of the ground-truth rows a batch of `steps`' layout gets: those of
    every task whose scenarios have that layout (Task.history_steps / future_steps), each table once."""
    found = {(t.truth_table, t.truth_rows) for t in TASKS.values()
             if (t.history_steps, t.future_steps) == (steps.history, steps.future)}
    return sorted(found)

def existing_scenario_ids(con: duckdb.DuckDBPyConnection, scenario_ids: Iterable[str]) -> set[str]:
    """Those of `scenario_ids` already in `scenarios`."""
    # a list parameter, not a registered Arrow table: the first Arrow scan makes DuckDB import
    # pandas, which ingest does in the background meanwhile
    rows = con.execute(
        "select scenario_id from scenarios where scenario_id in (select unnest($ids))",
        {"ids": list(scenario_ids)},
    ).fetchall()
    return {r[0] for r in rows}


def existing_sources(con: duckdb.DuckDBPyConnection, scenario_ids: Iterable[str]) -> dict[str, str]:
    """Those of `scenario_ids` already in `scenarios`, each with the source_uri it was read from."""
    rows = con.execute(
        "select scenario_id, source_uri from scenarios where scenario_id in (select unnest($ids))",
        {"ids": list(scenario_ids)},
    ).fetchall()
    return dict(rows)


def insert_registered(con: duckdb.DuckDBPyConnection, columns: dict[str, list[str]], truth: list[tuple[str, str]],
                      replace: bool) -> None:
    """The one insert of a batch whose rows are registered as `_fmae_<table>` (`columns`: scenarios first, then
    each child table, with the columns to insert), in one transaction: with `replace`, the batch's scenarios
    deleted from every table first and their forecasts rescored after; `truth`: (ground-truth table, select
    of its rows). Used by `_insert` (a batch's rows in memory) and by the staged parts' load (parts.py)."""
    # transaction(): a failed commit has ended the transaction already ("cannot rollback - no
    # transaction is active"), and that never hides the error that matters
    with transaction(con):
        if replace:
            for table in (*CHILD_TABLES, "scenarios"):
                con.execute(f"delete from {table} where scenario_id in (select scenario_id from _fmae_scenarios)")
        for table, names in columns.items():
            listed = ", ".join(names)
            con.execute(f"insert into {table} ({listed}) select {listed} from _fmae_{table}")
        for table, select in truth:
            con.execute(f"insert into {table} by name {select}")
        if replace:
            rescore_predictions(con, "_fmae_scenarios")


def _insert(con: duckdb.DuckDBPyConnection, batch: TableBatch, replace: bool, steps: StepLayout = AV2_STEPS) -> None:
    now = dt.datetime.now()
    scenarios = scenarios_table(batch.scenarios).append_column(
        "ingested_at", pa.array([now] * len(batch), pa.timestamp("us"))
    )
    tables = {"scenarios": scenarios, "object_states": batch.object_states, "lane_segments": batch.lane_segments,
              "drivable_areas": batch.drivable}
    truth = [(table, sql.internal(fragment)) for table, fragment in truth_writes(steps)]
    with registered(con, **{f"_fmae_{table}": rows for table, rows in tables.items()}):
        insert_registered(con, {table: rows.column_names for table, rows in tables.items()}, truth, replace)


def screen_batch(batch: TableBatch, steps: StepLayout = AV2_STEPS) -> tuple[TableBatch | None, list[IngestFailure]]:
    """The scenarios of `batch` the writer takes (None: none) and a "validate" failure for each implausible
    one (fmae_eval/ingest/validation.py): the writer's screening, wherever it runs (here before an insert,
    or on a Ray worker before its rows are staged: fmae_eval/ingest/parts.py)."""
    refused = implausible_scenarios(batch, steps)
    if not refused:
        return batch, []
    scenarios = batch.split()
    failures = [IngestFailure(scenarios[i].scenario["source_uri"], scenarios[i].scenario_id, "validate", why)
                for i, why in sorted(refused.items())]
    kept = [s for i, s in enumerate(scenarios) if i not in refused]
    return (TableBatch.of(kept) if kept else None), failures


def write_batch(con: duckdb.DuckDBPyConnection, batch: TableBatch, replace: bool,
                steps: StepLayout = AV2_STEPS) -> list[IngestFailure]:
    """Inserts a batch in one transaction; if that fails, retries scenario by scenario.
    `steps`: the step layout of the batch's source (a scenario with more steps is refused).

    Returns the scenarios that could not be written (recorded by the caller), so one bad
    scenario never costs the rest of the batch and none is ever half written. Raises
    DatabaseWriteFailed, having written nothing of the batch, when the database or its disk
    fails. Callers that count what was committed write inside `stopping.signals_deferred()`,
    counting included, so that Ctrl-C never lands between a commit and its count.
    """
    if not len(batch):
        return []
    screened, failures = screen_batch(batch, steps)
    if screened is None:
        return failures
    batch = screened
    try:
        _insert(con, batch, replace, steps)
        return failures
    except (duckdb.Error, OutOfRange) as exc:
        if is_storage_failure(exc):
            raise storage_failure(exc, f"writing a batch of {len(batch)} scenarios") from exc
    refused_count = len(failures)
    for n, scenario in enumerate(batch.split()):
        try:
            _insert(con, TableBatch.of([scenario]), replace, steps)
        except OutOfRange as exc:
            failures.append(IngestFailure(scenario.scenario["source_uri"], scenario.scenario_id, "validate", str(exc)))
        except duckdb.Error as exc:
            if is_storage_failure(exc):
                raise storage_failure(exc, f"writing scenario {scenario.scenario_id}",
                                      n - (len(failures) - refused_count)) from exc
            reason = str(exc).strip().splitlines()[0]
            failures.append(IngestFailure(scenario.scenario["source_uri"], scenario.scenario_id, "write", reason))
    return failures
