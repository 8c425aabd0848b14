"""Schema application: the SQL constants and macros, the table migrations of ``schemas/`` not yet
recorded in ``schema_version`` (each once, in its own transaction, with its backfill), then the
views of ``schemas/views/``; and the version check that refuses a file of a newer fmae."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import duckdb

from fmae_eval import constants, sql, vocabulary
from fmae_eval.database.mode_scores import score_modes
from fmae_eval.database.transaction import transaction
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.stopping import signals_deferred
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, TASKS, Task

# Constants the SQL reads as macros (`select av2_miss_threshold_m()`), from their one Python definition
# (a list: a double[] macro).
SQL_CONSTANTS: dict[str, int | float | list[float]] = {
    "av2_current_timestep": constants.AV2_CURRENT_TIMESTEP_INDEX,
    "av2_last_timestep": constants.AV2_SCENARIO_NUM_TIMESTEPS - 1,
    "av2_future_num_timesteps": constants.AV2_FUTURE_NUM_TIMESTEPS,
    "av2_sampling_hz": constants.AV2_SAMPLING_HZ,
    "av2_miss_threshold_m": constants.AV2_MISS_THRESHOLD_M,
    "difficulty_focal_cv_fde_bounds_m": list(constants.DIFFICULTY_FOCAL_CV_FDE_BOUNDS_M),
    "difficulty_scored_cv_fde_bounds_m": list(constants.DIFFICULTY_SCORED_CV_FDE_BOUNDS_M),
    "womd_current_timestep": constants.WOMD_HISTORY_NUM_TIMESTEPS - 1,
    "womd_future_num_timesteps": constants.WOMD_FUTURE_NUM_TIMESTEPS,
    "womd_horizon_steps": [round(s * constants.AV2_SAMPLING_HZ) for s in constants.WOMD_HORIZONS_S],
    "womd_lateral_miss_thresholds_m": list(constants.WOMD_LATERAL_MISS_THRESHOLDS_M),
    "womd_longitudinal_miss_thresholds_m": list(constants.WOMD_LONGITUDINAL_MISS_THRESHOLDS_M),
    "womd_speed_scale_bounds_mps": list(constants.WOMD_SPEED_SCALE_BOUNDS_MPS),
    "womd_speed_scales": list(constants.WOMD_SPEED_SCALES),
    "womd_max_scored_modes": constants.WOMD_MAX_SCORED_MODES,
}

# Migration versions that once created what are now views (schemas/views/): databases made
# before the move have them recorded, and they are not a sign of a newer fmae.
RETIRED_MIGRATIONS: dict[int, str] = {23: "scenario_metrics", 24: "scenario_slices"}


def known_versions() -> set[int]:
    """Every migration version this fmae knows, retired ones included."""
    return {m.version for m in sql.migrations()} | set(RETIRED_MIGRATIONS)


def _recorded_versions(con: duckdb.DuckDBPyConnection) -> set[int] | None:
    """The schema versions an fmae database records; None for a file that is not one (yet)."""
    has_table = con.execute(
        "select count(*) from information_schema.tables where table_name = 'schema_version' "
        "and table_schema = 'main'").fetchall()[0][0]
    if not has_table:
        return None
    return {row[0] for row in con.execute("select version from schema_version").fetchall()}


def check_version(con: duckdb.DuckDBPyConnection, path: Path) -> None:
    """Refuses a database whose schema was made by a newer fmae."""
    recorded = _recorded_versions(con)
    if recorded is None:
        return
    newer = sorted(recorded - known_versions())
    if newer and newer[-1] > max(known_versions()):
        raise FmaeError(f"{path}: made by a newer fmae (schema version {newer[-1]}, this one knows up to "
                        f"{max(known_versions())}); upgrade fmae to open it")


def _define_constants(con: duckdb.DuckDBPyConnection, temporary: bool) -> None:
    scope = "temporary " if temporary else ""
    for name, value in SQL_CONSTANTS.items():
        kind = "integer" if isinstance(value, int) else "double[]" if isinstance(value, list) else "double"
        con.execute(f"create or replace {scope}macro {name}() as {value!r}::{kind}")


def _backfill_scored_ground_truth(con: duckdb.DuckDBPyConnection) -> None:
    """Migration 026: the scored tracks' ground truth of the scenarios already ingested, the scored
    rows of the ground-truth fragment ingest runs on each batch (here over the whole object_states)."""
    con.execute("create or replace temporary view _fmae_scenarios as select * from scenarios")
    con.execute("create or replace temporary view _fmae_object_states as select * from object_states")
    try:
        con.execute("insert into scored_ground_truth (scenario_id, track_id, object_type, object_category, "
                    "current_x, current_y, current_velocity_x, current_velocity_y, x, y) "
                    "select scenario_id, track_id, object_type, object_category, current_x, current_y, "
                    f"current_velocity_x, current_velocity_y, x, y from ({sql.internal('ground_truth')}) where scored")
    finally:
        con.execute("drop view if exists _fmae_object_states")
        con.execute("drop view if exists _fmae_scenarios")


def _move_ground_truth(con: duckdb.DuckDBPyConnection) -> None:
    """Migration 040: the rows of the tables focal_ground_truth and scored_ground_truth moved into
    ground_truth, then the two tables dropped (views of the same names replace them)."""
    for table in ("focal_ground_truth", "scored_ground_truth"):
        con.execute(f"create or replace temporary view _fmae_{table} as select * from main.{table}")
    try:
        con.execute(f"insert into ground_truth {sql.internal('ground_truth_moved')}")
    finally:
        for table in ("focal_ground_truth", "scored_ground_truth"):
            con.execute(f"drop view if exists _fmae_{table}")
    for table in ("focal_ground_truth", "scored_ground_truth"):
        con.execute(f"drop table main.{table}")


def rescore_rows(con: duckdb.DuckDBPyConnection, task: Task, scenarios_relation: str | None = None) -> None:
    """Recomputes ade_m / fde_m (and displacement_m where the task stores it: Task.step_displacements) of
    the stored forecast rows of `task` (its predictions table) against
    its current ground truth, by its error fragment: the rows of the scenarios in `scenarios_relation`
    (a relation with a scenario_id column), or every row when None.

    The one computation behind `fmae_eval.scoring.rescore_predictions` (ingest) and migration 027.
    """
    table = task.predictions_table
    displacements = ", displacement_m = e.displacement_m" if task.step_displacements else ""
    where = "" if scenarios_relation is None else \
        f" where scenario_id in (select scenario_id from {scenarios_relation})"
    con.execute(f"""
        create or replace temporary table staged_predictions as
        select run, scenario_id, track_id, mode, probability, x, y from {table}{where}
    """)
    try:
        con.execute(f"""
            update {table} p set ade_m = e.ade_m, fde_m = e.fde_m{displacements}
            from ({sql.prediction_errors(task)}) e
            where p.run = e.run and p.scenario_id = e.scenario_id and p.track_id = e.track_id
              and p.mode = e.mode
        """)
    finally:
        con.execute("drop table if exists staged_predictions")


def _backfill_joint_prediction_errors(con: duckdb.DuckDBPyConnection) -> None:
    """Migration 027: the per-row errors of the multi-agent runs already stored."""
    rescore_rows(con, TASKS[MULTI_AGENT])


def _backfill_per_task(con: duckdb.DuckDBPyConnection, wanted: Callable[[Task], bool],
                       fill: Callable[[duckdb.DuckDBPyConnection, Task], object]) -> None:
    """`fill(con, task)` for every task `wanted` picks, each against its ground-truth view defined here
    (temporary, from its current file): the views are created after all migrations, so a file upgraded
    from before migration 040 has none yet."""
    definitions = {view.name: view.text for view in sql.views()}
    for task in TASKS.values():
        if not wanted(task):
            continue
        con.execute(re.sub(r"\bcreate\s+or\s+replace\s+view\b", "create or replace temporary view",
                           definitions[task.ground_truth], count=1, flags=re.IGNORECASE))
        try:
            fill(con, task)
        finally:
            con.execute(f"drop view if exists temp.{task.ground_truth}")


def _backfill_step_displacements(con: duckdb.DuckDBPyConnection) -> None:
    """Migration 046: displacement_m of the forecasts already stored, for every task that stores it."""
    _backfill_per_task(con, lambda task: bool(task.step_displacements), rescore_rows)


def _backfill_mode_scores(con: duckdb.DuckDBPyConnection) -> None:
    """Migration 047: the per-mode scores (fmae_eval/database/mode_scores.py) of the forecasts already stored,
    for every task that stores some."""
    _backfill_per_task(con, lambda task: bool(task.mode_scores), score_modes)


# Migrations whose new table or columns derive from rows the file already holds: filled in the
# migration's own transaction, right after its DDL (the SQL constants are defined before any
# migration runs, so the fragments can use them); 040 also drops the two tables it replaces.
BACKFILLS = {26: _backfill_scored_ground_truth, 27: _backfill_joint_prediction_errors, 40: _move_ground_truth,
             46: _backfill_step_displacements, 47: _backfill_mode_scores}


def metric_columns() -> dict[str, tuple[str, ...]]:
    """The tables holding one column per metric, named as the metric, and those columns, from the
    vocabulary (fmae_eval/vocabulary.py METRICS): train_epochs has the single-agent metrics training
    validation computes (`training`), sweep_results those of the sweep table (`sweep`)."""
    return {"train_epochs": vocabulary.metric_names(SINGLE_AGENT, training=True),
            "sweep_results": tuple(m.name for m in vocabulary.METRICS if m.sweep)}


def missing_metric_columns(con: duckdb.DuckDBPyConnection) -> list[tuple[str, str]]:
    """(table, column) of each metric column (`metric_columns`) an existing table lacks: a metric
    added to the vocabulary since the file was made."""
    have = {(t.lower(), c.lower()) for t, c in con.execute(
        "select table_name, column_name from information_schema.columns where table_schema = 'main' "
        "and table_catalog = current_database()").fetchall()}
    tables = {t for t, _ in have}
    return [(table, column) for table, columns in metric_columns().items() if table in tables
            for column in columns if (table, column.lower()) not in have]


def pending_migrations(con: duckdb.DuckDBPyConnection) -> list[int]:
    """The migrations an fmae database has not had yet: all of them for an empty file (what a
    writer killed before it created anything leaves), none for a file with other tables."""
    recorded = _recorded_versions(con)
    if recorded is None:
        tables = con.execute("select count(*) from information_schema.tables where table_schema = 'main'").fetchall()
        recorded = set() if tables[0][0] == 0 else {m.version for m in sql.migrations()}
    return sorted(m.version for m in sql.migrations() if m.version not in recorded)


def _define_functions(con: duckdb.DuckDBPyConnection, temporary: bool) -> None:
    """The SQL constants, then the macros of schemas/macros/ (which may use them)."""
    _define_constants(con, temporary)
    for macro in sql.macros():
        text = macro.text
        if temporary:
            text = re.sub(r"\bcreate\s+or\s+replace\s+macro\b", "create or replace temporary macro", text,
                          flags=re.IGNORECASE)
        try:
            con.execute(text)
        except duckdb.Error as exc:
            raise FmaeError(f"{macro.origin}: failed to create the macro: {first_line(exc)}") from exc


def define_macros(con: duckdb.DuckDBPyConnection) -> None:
    """The SQL constants and macros alone, as temporary objects: what a fragment over rows of fmae's tables
    needs in a connection without them (an in-memory one of a Ray task)."""
    _define_functions(con, temporary=True)


def define_sql_objects(con: duckdb.DuckDBPyConnection, temporary: bool) -> None:
    """The SQL constants and macros, then the views, from their current definitions."""
    _define_functions(con, temporary)
    for view in sql.views():
        text = view.text
        if temporary:
            text = re.sub(r"\bcreate\s+or\s+replace\s+view\b", "create or replace temporary view", text,
                          count=1, flags=re.IGNORECASE)
        try:
            con.execute(text)
        except duckdb.Error as exc:
            raise FmaeError(f"{view.origin}: failed to create the view: {first_line(exc)}") from exc


def apply_schema(con: duckdb.DuckDBPyConnection, path: Path | str = "") -> list[int]:
    """Applies the migrations not yet recorded in ``schema_version``, then adds the metric columns
    a table lacks (`missing_metric_columns`: a new metric needs no migration of its own), then the
    constants and views; returns the versions applied. Ctrl-C or SIGTERM meanwhile takes effect once it
    is done (cut inside a migration, DuckDB would abort its transaction, and the error would read as a
    broken migration)."""
    with signals_deferred():
        return _apply_schema(con, path)


def _apply_schema(con: duckdb.DuckDBPyConnection, path: Path | str) -> list[int]:
    con.execute(
        "create table if not exists schema_version ("
        " version integer primary key, name varchar not null, applied_at timestamp not null)"
    )
    done = {row[0] for row in con.execute("select version from schema_version").fetchall()}
    applied = []
    migrations = sql.migrations()
    with transaction(con):
        _define_functions(con, temporary=False)  # the backfills' fragments use them
    for migration in migrations:
        if migration.version in done:
            continue
        try:
            with transaction(con):
                con.execute(migration.text)
                if migration.version in BACKFILLS:
                    BACKFILLS[migration.version](con)
                con.execute("insert into schema_version (version, name, applied_at) values (?, ?, current_timestamp)",
                            [migration.version, migration.name])
        except duckdb.Error as exc:
            raise FmaeError(f"{migration.origin}: failed to apply to {path}: {first_line(exc)}") from exc
        applied.append(migration.version)
    with transaction(con):
        for table, column in missing_metric_columns(con):
            con.execute(f'alter table {table} add column "{column}" double')
        define_sql_objects(con, temporary=False)
    return applied


def define_sql_constants(con: duckdb.DuckDBPyConnection) -> None:
    """The SQL constants (SQL_CONSTANTS as macros) on a connection that has no fmae schema, such as the
    in-memory one on which a Ray actor runs the constant-velocity fragment over rows it was sent."""
    _define_constants(con, temporary=True)
