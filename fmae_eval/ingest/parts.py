"""Ingest's staged parts (`--engine ray`, docs/cluster.md): the rows a Ray task read land as parts in a
staging folder beside the database, one Arrow IPC file per table, and the driver loads whole batches of parts,
one ``INSERT ... SELECT`` per table and one transaction a batch (the parts memory-mapped, never decoded),
through the writer's rules (writer.py): its screening (`screen_batch`) and the ground truth fragments, both run
by the task over its own rows before it stages them (the fragment in an in-memory DuckDB: the same SQL over
the same rows), `--replace`, and, should a batch's insert fail, the scenario-by-scenario retry of
`write_batch` that names the culprit.

Arrow IPC rather than Parquet: the driver's share is what does not spread over a cluster, and DuckDB reads a
memory-mapped IPC file without decoding it (measured on 512 synthetic scenarios: the object_states insert
1.2 ms of the driver's CPU a scenario from Arrow, 1.9 ms from Parquet), for parts about twice Parquet's
size on the shared filesystem.

Exactly once:

- a part is named after its task (``<task>-<table>.arrow`` in the run's folder), written under a temporary
  name and renamed: a task that Ray runs again (its worker died) replaces its own parts, never adds a second;
- the driver loads only the parts its tasks reported, each once, and removes them once their batch is
  committed;
- the run's folder is named after the driver (``.<db name>.ingest-<pid>@<host>+<random>``, removed at the
  end): the folder of a killed driver is removed by the next run on that database, never loaded (the
  scenarios it had committed are present then, and skipped; the others are read again).

The staging folder is to be visible to the workers at the same path as on the driver (a shared filesystem,
as the inputs are). A task that cannot see it sends its rows back through Ray instead, which the driver writes
as a local run does (`write_batch`: correct, the driver doing more), and the run's summary says so
(`UNSEEN_NOTE`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import shutil
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.compute as pc

from fmae_eval import sql
from fmae_eval.database.sandbox import open_duckdb
from fmae_eval.database.schema import define_macros
from fmae_eval.database.scratch import make_folder, remove_orphans
from fmae_eval.database.transaction import registered
from fmae_eval.errors import FmaeError
from fmae_eval.failures import DatabaseWriteFailed, IngestFailure, is_storage_failure, storage_failure
from fmae_eval.ingest.steps import AV2_STEPS, StepLayout
from fmae_eval.ingest.tables import TableBatch, scenarios_table
from fmae_eval.ingest.writer import insert_registered, screen_batch, truth_writes, write_batch
from fmae_eval.narrow import OutOfRange

STAGED_TABLES: tuple[str, ...] = ("scenarios", "object_states", "lane_segments", "drivable_areas")
"""The tables a task's part holds rows of, one file each (scenarios first: the others' rows belong to them),
besides the ground-truth tables of its step layout (writer.truth_writes)."""
FOLDER_PREFIX = ".{name}.ingest-"  # the staging folders of the database `name`, one per run
UNSEEN_NOTE = ("{count} chunk(s) of rows came back through Ray, their worker not seeing the staging folder {folder} "
               "(the driver wrote them itself, more slowly): put the database in a folder every node mounts at "
               "the same path")


@dataclass(frozen=True)
class StagedBatch:
    """Scenarios a task staged: their `scenarios` rows (small; for the summary and the messages) and the
    part file of each of STAGED_TABLES. `keep`: the scenario ids to load (None: all of them; a log's windows
    that the driver's screening leaves out are not loaded)."""

    scenarios: tuple[dict, ...]
    paths: tuple[tuple[str, str], ...]  # (table, part path): STAGED_TABLES in order, then the truth tables
    keep: frozenset[str] | None = None

    def __len__(self) -> int:
        return len(self.scenarios)

    def only(self, scenario_ids: set[str]) -> StagedBatch | None:
        """The staged scenarios among `scenario_ids` (None: none of them)."""
        kept = tuple(s for s in self.scenarios if s["scenario_id"] in scenario_ids)
        if not kept:
            return None
        if len(kept) == len(self.scenarios):
            return self
        return replace(self, scenarios=kept, keep=frozenset(s["scenario_id"] for s in kept))

    def table(self) -> TableBatch:
        """The staged rows read back as one batch (the writer's scenario-by-scenario path)."""
        read = {table: read_part(path) for table, path in self.paths if table in STAGED_TABLES}
        if self.keep is not None:
            wanted = pa.array(sorted(self.keep), pa.string())
            read = {t: rows.filter(pc.is_in(pc.cast(rows.column("scenario_id"), pa.string()), value_set=wanted))
                    for t, rows in read.items()}
        ids = [s["scenario_id"] for s in self.scenarios]

        def counts(table: str) -> tuple[int, ...]:
            found = Counter(pc.cast(read[table].column("scenario_id"), pa.string()).to_pylist())
            return tuple(found.get(i, 0) for i in ids)

        return TableBatch(self.scenarios, read["object_states"], read["lane_segments"], counts("object_states"),
                          counts("lane_segments"), read["drivable_areas"], counts("drivable_areas"))

    def remove(self) -> None:
        """Deletes the part files (once their rows are committed)."""
        for _, path in self.paths:
            with contextlib.suppress(OSError):
                os.unlink(path)


# -- the staging folder (driver) -------------------------------------------------------------------


def database_path(con: duckdb.DuckDBPyConnection) -> Path:
    """The file of the database `con` writes; FmaeError for an in-memory one (parts need a folder beside it)."""
    rows = con.execute("select path from duckdb_databases() where database_name = current_database()").fetchall()
    row = rows[0] if rows else None
    if row is None or not row[0]:
        raise FmaeError("--engine ray stages rows beside the database: give --db a database file")
    return Path(row[0]).resolve()


@contextlib.contextmanager
def staging_folder(con: duckdb.DuckDBPyConnection) -> Iterator[Path]:
    """This run's staging folder beside the database of `con` (the folders of killed runs removed first),
    removed with what is left in it when the run ends, however it ends."""
    db = database_path(con)
    prefix = FOLDER_PREFIX.format(name=db.name)
    remove_orphans(db.parent, prefix)
    folder = make_folder(db.parent, prefix, "ingest --engine ray stages the rows its tasks read in")
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# -- a task's side (worker) ----------------------------------------------------------------------------


def _scenario_rows(batch: TableBatch) -> tuple[TableBatch | None, pa.Table | None, list[IngestFailure]]:
    """`batch`'s `scenarios` rows as their table, with the batch of the scenarios kept: a value of a scenario
    that does not fit its column (OutOfRange) refuses that scenario at "validate", as the writer does."""
    try:
        return batch, scenarios_table(batch.scenarios), []
    except OutOfRange:
        pass
    kept, failures = [], []
    for scenario in batch.split():
        try:
            scenarios_table([scenario.scenario])
            kept.append(scenario)
        except OutOfRange as exc:
            failures.append(IngestFailure(scenario.scenario["source_uri"], scenario.scenario_id, "validate", str(exc)))
    if not kept:
        return None, None, failures
    kept_batch = TableBatch.of(kept)
    return kept_batch, scenarios_table(kept_batch.scenarios), failures


def _write_part(rows: pa.Table, path: Path) -> None:
    """`rows` as the Arrow IPC file `path`, whole or absent: written beside it, then renamed over it (a task run
    again replaces its own part)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, rows.schema) as writer:
            writer.write_table(rows)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_part(path: str) -> pa.Table:
    """A part's rows, memory-mapped (valid while the table lives, even once the file is removed)."""
    with pa.memory_map(path) as source:
        return pa.ipc.open_file(source).read_all()


_truth_con: duckdb.DuckDBPyConnection | None = None  # a task process's, made at its first use


def _truth_rows(scenarios: pa.Table, objects: pa.Table, steps: StepLayout) -> dict[str, pa.Table]:
    """The ground-truth rows of a batch (table -> rows), by the writer's own fragments over its rows
    (`_fmae_scenarios`, `_fmae_object_states`) in an in-memory DuckDB with fmae's macros, made once per process."""
    global _truth_con
    if _truth_con is None:
        con = open_duckdb(":memory:", read_only=False, closed=False)
        define_macros(con)
        _truth_con = con
    with registered(_truth_con, _fmae_scenarios=scenarios, _fmae_object_states=objects):
        return {table: _truth_con.sql(sql.internal(fragment)).to_arrow_table() for table, fragment in truth_writes(steps)}


def stage_batch(batch: TableBatch | None, folder: str, name: str,
                steps: StepLayout = AV2_STEPS) -> tuple[StagedBatch | TableBatch | None, list[IngestFailure]]:
    """A task's rows screened as the writer screens them, with their ground-truth rows, written as the parts
    `<folder>/<name>-<table>.arrow`; returns what was staged (None: nothing) and the scenarios refused.
    Where this worker cannot see `folder`, `batch` itself, unscreened, for the driver to write."""
    if batch is None or not len(batch):
        return None, []
    if not os.path.isdir(folder):
        return batch, []
    kept, failures = screen_batch(batch, steps)
    if kept is None:
        return None, failures
    kept, scenarios, refused = _scenario_rows(kept)
    failures += refused
    if kept is None or scenarios is None:
        return None, failures
    tables = {"scenarios": scenarios, "object_states": kept.object_states, "lane_segments": kept.lane_segments,
              "drivable_areas": kept.drivable}
    tables |= _truth_rows(scenarios, kept.object_states, steps)
    paths = []
    for table, rows in tables.items():
        path = Path(folder) / f"{name}-{table}.arrow"
        _write_part(rows, path)
        paths.append((table, str(path)))
    return StagedBatch(kept.scenarios, tuple(paths)), failures


# -- loading (driver) ------------------------------------------------------------------------------


def _quoted(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _load(con: duckdb.DuckDBPyConnection, staged: list[StagedBatch], replace_present: bool,
          steps: StepLayout) -> None:
    """Every part of `staged` into its table in one transaction, by the writer's own insert (`insert_registered`): each
    table's parts memory-mapped and registered as one Arrow table, `_fmae_<table>` the view over it (only the
    scenarios each batch's `keep` names), one insert per table."""
    now = dt.datetime.now()
    tables: dict[str, list[pa.Table]] = {}
    for one in staged:
        for table, path in one.paths:
            tables.setdefault(table, []).append(read_part(path))
    parts = {table: pa.concat_tables(rows) for table, rows in tables.items()}
    scenarios = parts["scenarios"]
    parts["scenarios"] = scenarios.append_column("ingested_at", pa.array([now] * scenarios.num_rows, pa.timestamp("us")))
    kept = None
    if any(one.keep is not None for one in staged):
        kept = sorted(s["scenario_id"] for one in staged for s in one.scenarios)
    where = "" if kept is None else f" where scenario_id in ({', '.join(_quoted(i) for i in kept)})"
    truth = [(t, f"select * from _fmae_{t}") for t in parts if t not in STAGED_TABLES]
    with registered(con, **{f"_fmae_part_{t}": rows for t, rows in parts.items()}):
        for table in parts:
            con.execute(f"create or replace temp view _fmae_{table} as select * from _fmae_part_{table}{where}")
        try:
            insert_registered(con, {t: parts[t].column_names for t in STAGED_TABLES}, truth, replace_present)
        finally:
            for table in parts:
                with contextlib.suppress(duckdb.Error):
                    con.execute(f"drop view if exists _fmae_{table}")


def write_staged(con: duckdb.DuckDBPyConnection, staged: list[StagedBatch], replace_present: bool,
                 steps: StepLayout = AV2_STEPS) -> list[IngestFailure]:
    """Loads `staged` (screened by their tasks) in one transaction and removes their parts; should the insert
    fail because of a scenario's rows, each batch is written through `write_batch` instead, which finds the
    culprit. Returns the scenarios that could not be written; raises DatabaseWriteFailed, having written
    nothing more, when the database or its disk fails (the parts are then left to the folder's removal)."""
    staged = [s for s in staged if len(s)]
    if not staged:
        return []
    failures: list[IngestFailure] = []
    try:
        _load(con, staged, replace_present, steps)
    except duckdb.Error as exc:
        if is_storage_failure(exc):
            raise storage_failure(exc, f"writing a batch of {sum(len(s) for s in staged)} scenarios") from exc
        committed = 0
        for one in staged:
            try:
                found = write_batch(con, one.table(), replace_present, steps)
            except DatabaseWriteFailed as failed:
                raise DatabaseWriteFailed(str(failed), committed + failed.committed) from failed
            committed += len(one) - len(found)
            failures += found
    for one in staged:
        one.remove()
    return failures
