"""`fmae check`: the invariants of an fmae database, each a query that lists what breaks it.

Every check is one SQL query over the tables (read-only) that returns one row per violation,
as a one-line description naming the scenario, run or table and what is wrong. The list is
the contract every writer (ingest, features, predict, import, train) keeps, whatever kills it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import duckdb
import numpy as np

from fmae_eval import sql
from fmae_eval.constants import COORDINATE_BOUND_TEXT, MAX_ABS_COORDINATE_M, PROBABILITY_SUM_TOLERANCE
from fmae_eval.database.holders import holder_gone
from fmae_eval.database.mode_scores import SCORED_MODES, fresh_scores, stage_rows, task_scores
from fmae_eval.features.constants import FEATURE_TASKS, FeatureTask
from fmae_eval.scoring import fresh_drivable_flags
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task

SHOWN_PER_CHECK = 20  # violations listed per check; the rest are counted

ERROR_TOLERANCE_M = 1e-9  # stored per-mode errors must equal a fresh computation to this
PROBABILITY_TOLERANCE = 1e-6  # a multi-agent scenario's joint-mode probabilities sum to 1 within this


@dataclass(frozen=True)
class Violation:
    """One violation found by a check."""
    check: str
    detail: str

    def line(self) -> str:
        """The violation in one line: `<check>: <detail>`."""
        return f"{self.check}: {self.detail}"


@dataclass(frozen=True)
class Check:
    """One consistency check: its name, what it checks, and the SQL listing its violations (one column)."""
    name: str
    description: str
    query: str  # returns one column of violation descriptions


_STEP_BITS = 126  # a step mask is a hugeint: bits 0..126 (bit 127 is its sign)


def _duplicates(table: str, key: tuple[str, ...], screen: str | None = None) -> Check:
    """The rows of `table` sharing `key`. With `screen` ("hash" or "steps") a big table is first screened
    in one cheap pass and only the screened rows are grouped by the whole key (the same rows come out):

    - "hash": the rows whose key hashes to a hash of more than one row (a single 64-bit group key
      instead of the columns; two keys sharing a hash only screen in more rows);
    - "steps": per hash of the key's leading columns, a mask of its last column (an integer, the
      timestep; a value outside 0..126 takes the bit of the nearer end), screened in where the
      mask has fewer bits than rows.

    Both pass every duplicated key (its rows share the hash and count twice against one bit; a
    NULL sets no bit), and keep the group-by's hash table at one entry per track (steps) or its key
    at 8 bytes (hash): grouping tens of millions of object_states rows by the whole key cost 1.38x
    more CPU per scenario at 20,064 scenarios than at 1,064, and 8-10x this screen (bench/check_bench.py).
    """
    columns = ", ".join(key)
    shown = " || ' ' || ".join(f"'{c}=' || {c}::varchar" for c in key)
    described = f"no two {table} rows share ({columns})"
    listed = f"select {table!r} || ': ' || count(*)::varchar || ' rows with ' || {shown} from {table}"
    if screen is None:
        return Check(f"duplicate_{table}", described,
                     f"{listed} group by {columns} having count(*) > 1 order by {columns}")
    if screen == "hash":
        hashed, flagged = f"hash({columns})", "count(*) > 1"
    else:
        step = key[-1]
        hashed = f"hash({', '.join(key[:-1])})"
        bit = f"1::hugeint << greatest(least({step}, {_STEP_BITS}), 0)::hugeint"
        flagged = f"count(*) > coalesce(bit_count(bit_or({bit})), 0)"
    return Check(f"duplicate_{table}", described,
                 f"with flagged as (select {hashed} as h from {table} group by 1 having {flagged}) "
                 f"{listed} where {hashed} in (select h from flagged) "
                 f"group by {columns} having count(*) > 1 order by {columns}")


def _orphans(table: str, column: str, parent: str, parent_column: str) -> Check:
    return Check(
        f"orphan_{table}",
        f"every {table} row belongs to a {parent} row",
        f"select {table!r} || ': ' || count(*)::varchar || ' rows of {column} ' || t.{column}::varchar "
        f"|| ' which is not in {parent}' from {table} t "
        f"where t.{column} not in (select {parent_column} from {parent}) group by t.{column} order by t.{column}",
    )


# The run_counts check, from TASKS: each task's rows counted in its predictions table (the table
# named with them), and the predictions table of a task name (NULL for a name no task has).
_COUNTED = "\n            union all\n            ".join(
    f"select run, '{t.name}' as task, '{t.predictions_table}' as predictions_table, "
    f"count(distinct scenario_id) as scenarios, max(mode) + 1 as modes from {t.predictions_table} group by run"
    for t in TASKS.values())
_BOUND = f"{MAX_ABS_COORDINATE_M:.0e}"
_BOUND_TEXT = COORDINATE_BOUND_TEXT


def _within(column: str) -> str:
    """SQL: every value of the list `column` is finite and within MAX_ABS_COORDINATE_M (NaN is
    DuckDB's largest double, so it fails the comparison)."""
    return f"list_max(list_transform({column}, lambda v: abs(v))) < {_BOUND}"


def _beyond(column: str) -> str:
    """SQL: a value of the list `column` is infinite or beyond MAX_ABS_COORDINATE_M (a NaN is not:
    a degenerate lane's centerline may hold NaN, fmae_eval/ingest/lanes.py)."""
    return f"list_bool_or(list_transform({column}, lambda v: not isnan(v) and abs(v) >= {_BOUND}))"


def _differs(a: str, b: str) -> str:
    """SQL: two stored errors differ by more than the tolerance (the same infinity or NaN twice
    does not: it is reported by finite_errors, not as a changed ground truth)."""
    return f"({a} != {b} and not (abs({a} - {b}) <= {{tolerance}}))"


_LANE_XY = ("left_boundary_x", "left_boundary_y", "right_boundary_x", "right_boundary_y", "centerline_x",
            "centerline_y")
_COORDINATES = "\n        union all\n        ".join([
    "select scenario_id as k1, '' as k2, 'scenario ' || scenario_id || ': ' || count(*)::varchar "
    f"|| ' object_states rows with a position that is not finite or not within {_BOUND_TEXT}' "
    f"from object_states where not (abs(position_x) < {_BOUND} and abs(position_y) < {_BOUND}) group by scenario_id",
    "select scenario_id, '', 'scenario ' || scenario_id || ': ' || count(*)::varchar "
    f"|| ' lane_segments rows with a boundary or centerline point beyond {_BOUND_TEXT}' "
    f"from lane_segments where {' or '.join(_beyond(c) for c in _LANE_XY)} group by scenario_id",
    *(f"select scenario_id, '', 'scenario ' || scenario_id || ': ' || count(*)::varchar "
      f"|| ' {table} rows with a position that is not finite or not within {_BOUND_TEXT}' from {table} "
      f"where not (abs(current_x) < {_BOUND} and abs(current_y) < {_BOUND} and {_within('x')} and {_within('y')}) "
      "group by scenario_id"
      for table in dict.fromkeys(t.ground_truth for t in TASKS.values())),
    *(f"select run, scenario_id, 'run ' || run || ', scenario ' || scenario_id || ': ' || count(*)::varchar "
      f"|| ' rows of {t.predictions_table} with a forecast position that is not finite or not within {_BOUND_TEXT}' "
      f"from {t.predictions_table} where not ({_within('x')} and {_within('y')}) group by run, scenario_id"
      for t in TASKS.values()),
])
# per task: each (run, scenario)'s modes, a joint mode's probability counted once (it is on each track's row);
# a task of marginal forecasts (Task.joint False): each track's modes
_PROBABILITIES = "\n        union all\n        ".join(
    f"""select run, scenario_id, 'run ' || run || ', scenario ' || scenario_id || ': ' || case
            when not bool_and(isfinite(p_min) and isfinite(p_max) and p_min >= 0 and p_max <= 1)
            then 'a probability in {t.predictions_table} is not finite or outside [0, 1]'
            else 'its modes'' probabilities in {t.predictions_table} sum to ' || round(sum(p_min), 6)::varchar
                 || ', not 1' end
        from (select run, scenario_id, {'' if t.joint else 'track_id, '}mode, min(probability) as p_min,
                     max(probability) as p_max
              from {t.predictions_table} group by run, scenario_id, {'' if t.joint else 'track_id, '}mode)
        group by run, scenario_id{'' if t.joint else ', track_id'}
        having not bool_and(isfinite(p_min) and isfinite(p_max) and p_min >= 0 and p_max <= 1)
            or not (abs(sum(p_min) - 1) <= {PROBABILITY_SUM_TOLERANCE})"""
    for t in TASKS.values())
_ERRORS = "\n        union all\n        ".join(
    f"select run, scenario_id, 'run ' || run || ', scenario ' || scenario_id || ': ' || count(*)::varchar "
    f"|| ' rows of {t.predictions_table} with an ade_m or fde_m that is not finite' "
    f"from {t.predictions_table} where not isfinite(ade_m) or not isfinite(fde_m) group by run, scenario_id"
    for t in TASKS.values())

# the rows of every task of joint forecasts (Task.joint), which the joint_modes check reads
_JOINT_ROWS = "(" + " union all ".join(f"select run, scenario_id, mode, probability from {t.predictions_table}"
                                       for t in TASKS.values() if t.joint) + ")"
_TABLE_OF = "case {task} " + " ".join(f"when '{t.name}' then '{t.predictions_table}'" for t in TASKS.values()) + " end"


def _task_rows(task: Task) -> tuple[Check, ...]:
    """`task`'s row checks, from its fields: no two rows of its ground truth (Task.ground_truth), its cached
    features (Task.feature_table, a task with features) or its forecasts (Task.predictions_table) share their
    key (a task of one track per scenario, Task.one_track, leaves track_id out of it), and each row belongs to
    an ingested scenario (a forecast row to a run). A ground truth or feature table that an earlier task of
    TASKS names too is checked with that task's rows only (once)."""
    track = () if task.one_track else ("track_id",)
    truth = (task.ground_truth,) if _first_naming(task, "ground_truth") else ()
    features = ((task.feature_table,) if task.has_model and task.feature_table and _first_naming(task, "feature_table")
                else ())  # as FEATURE_TASKS has them
    return (
        *(_duplicates(table, ("scenario_id", *track)) for table in truth),
        *(_duplicates(table, ("scenario_id",)) for table in features),
        _duplicates(task.predictions_table, ("run", "scenario_id", *track, "mode")),
        *(_orphans(table, "scenario_id", "scenarios", "scenario_id") for table in truth),
        *(_orphans(table, "scenario_id", "scenarios", "scenario_id") for table in features),
        _orphans(task.predictions_table, "run", "runs", "run"),
    )


def _first_naming(task: Task, field: str) -> bool:
    """Whether no task before `task` in TASKS (none, for a task not in TASKS) has the same `field` value."""
    value = getattr(task, field)
    return next((t for t in TASKS.values() if getattr(t, field) == value), task).name == task.name


def _feature_check(features: FeatureTask) -> Check:
    """The check that a task's cached feature rows (its Task.feature_table) are current or stale, never from the
    future nor of an extractor version newer than this fmae's (FeatureTask.version, as the module is imported);
    named after the table less "scenario_features" or "features" (feature_rows for scenario_features,
    multiagent_feature_rows for scenario_features_multiagent, womd_feature_rows for womd_features)."""
    table, task = features.table, features.task
    named = table.replace("scenario_features", "").replace("features", "").strip("_")
    version = features.version
    qualifier = f"{task.qualifier} " if task.qualifier else ""
    return Check(
        f"{named}_feature_rows" if named else "feature_rows",
        f"a cached {qualifier}feature row is from the scenario's latest ingest or older (then stale, rebuilt on the "
        f"next build), never from the future nor of an unknown {qualifier}extractor version",
        f"""
        select 'scenario ' || f.scenario_id || ': {qualifier}'
               || case when f.feature_version > {version}
                       then 'features of extractor version ' || f.feature_version::varchar
                            || ', newer than this fmae''s {version}'
                       else 'features built from an ingest newer than the scenario''s own' end
        from {table} f join scenarios s using (scenario_id)
        where f.feature_version > {version} or f.source_ingested_at > s.ingested_at
        order by f.scenario_id
        """,
    )


def _error_check(task: Task) -> Check:
    """The check that every stored error of `task`'s forecast rows (its predictions table's ade_m / fde_m)
    is the one the task's error fragment computes against its current ground truth; named after the
    predictions table (prediction_errors_current, joint_prediction_errors_current, ...)."""
    table = task.predictions_table
    return Check(
        f"{table.removesuffix('predictions')}prediction_errors_current",
        f"every stored error of a {task.name} run ({table}.ade_m / fde_m) is the one against the current "
        f"{task.ground_truth}",
        f"""
        with staged_predictions as (
            select run, scenario_id, track_id, mode, probability, x, y from {table}
        ),
        fresh as ({{errors_{table}}})
        select 'run ' || p.run || ', scenario ' || p.scenario_id || ': ' || count(*)::varchar
               || ' forecast rows were scored against a ground truth that has changed since (or before '
               || 'errors were stored); re-run fmae predict or the import (or fmae ingest --replace the scenario)'
        from {table} p join fresh f using (run, scenario_id, track_id, mode)
        where (p.fde_m is null) != (f.fde_m is null) or (p.ade_m is null) != (f.ade_m is null)
           or {{differs_fde}} or {{differs_ade}}
        group by p.run, p.scenario_id
        order by p.run, p.scenario_id
        """,
    )


CHECKS: tuple[Check, ...] = (
    Check(
        "scenario_object_states",
        "each scenario's object_states have its num_tracks tracks and num_timesteps timesteps",
        """
        with counted as (
            select scenario_id, count(distinct track_id) as tracks, count(distinct timestep) as steps
            from object_states group by scenario_id
        )
        select 'scenario ' || s.scenario_id || ': ' || coalesce(c.tracks, 0)::varchar || ' tracks and '
               || coalesce(c.steps, 0)::varchar || ' timesteps in object_states, the scenario says '
               || s.num_tracks::varchar || ' and ' || s.num_timesteps::varchar
        from scenarios s left join counted c using (scenario_id)
        where coalesce(c.tracks, 0) != s.num_tracks or coalesce(c.steps, 0) != s.num_timesteps
        order by s.scenario_id
        """,
    ),
    Check(
        "scenario_lane_segments",
        "each scenario has its num_lane_segments lane_segments rows",
        """
        with counted as (select scenario_id, count(*) as lanes from lane_segments group by scenario_id)
        select 'scenario ' || s.scenario_id || ': ' || coalesce(c.lanes, 0)::varchar
               || ' lane_segments rows, the scenario says ' || s.num_lane_segments::varchar
        from scenarios s left join counted c using (scenario_id)
        where coalesce(c.lanes, 0) != s.num_lane_segments
        order by s.scenario_id
        """,
    ),
    Check(
        "scenario_ground_truth",
        "a scenario has a focal_ground_truth row exactly when its focal track has the current step and "
        "every future step",
        """
        with focal as (
            select s.scenario_id,
                   count(*) filter (where o.timestep = av2_current_timestep()) = 1
                   and count(*) filter (where o.timestep > av2_current_timestep()
                                        and o.timestep <= av2_last_timestep()) = av2_future_num_timesteps()
                       as complete
            from scenarios s
            left join object_states o on o.scenario_id = s.scenario_id and o.track_id = s.focal_track_id
            group by s.scenario_id
        )
        select 'scenario ' || f.scenario_id || ': '
               || case when f.complete then 'its focal track has a full future but no focal_ground_truth row'
                       else 'has a focal_ground_truth row but its focal track has no full future' end
        from focal f left join focal_ground_truth g using (scenario_id)
        where f.complete != (g.scenario_id is not null)
        order by f.scenario_id
        """,
    ),
    _duplicates("object_states", ("scenario_id", "track_id", "timestep"), screen="steps"),
    _duplicates("lane_segments", ("scenario_id", "lane_id"), screen="hash"),
    _duplicates("train_epochs", ("run_name", "epoch")),
    _orphans("object_states", "scenario_id", "scenarios", "scenario_id"),
    _orphans("lane_segments", "scenario_id", "scenarios", "scenario_id"),
    _orphans("train_epochs", "run_name", "train_runs", "name"),
    Check(
        "scored_ground_truth",
        "a scenario has scored_ground_truth rows, one per scored track (category 2 or 3), exactly when every "
        "scored track has the current step and every future step",
        """
        with tracks as (
            select scenario_id, track_id,
                   count(*) filter (where timestep = av2_current_timestep()) = 1
                   and count(*) filter (where timestep > av2_current_timestep()
                                        and timestep <= av2_last_timestep()) = av2_future_num_timesteps()
                       as complete
            from object_states where object_category in (2, 3)
            group by scenario_id, track_id
        ),
        expected as (
            select scenario_id, case when bool_and(complete) then count(*) else 0 end as tracks
            from tracks group by scenario_id
        ),
        stored as (select scenario_id, count(*) as tracks from scored_ground_truth group by scenario_id)
        select 'scenario ' || scenario_id || ': ' || coalesce(s.tracks, 0)::varchar
               || ' scored_ground_truth rows, its object_states give ' || coalesce(e.tracks, 0)::varchar
               || ' (one per scored track when all have a full future, else none); re-ingest it with --replace'
        from expected e full join stored s using (scenario_id)
        where coalesce(e.tracks, 0) != coalesce(s.tracks, 0)
        order by scenario_id
        """,
    ),
    *(check for task in TASKS.values() for check in _task_rows(task)),
    Check(
        "run_counts",
        "each run's num_scenarios and num_modes match its rows (predictions for single-agent runs, "
        "joint_predictions for multi-agent ones), and no run has rows in the other task's table",
        f"""
        with counted as (
            {_COUNTED}
        )
        select 'run ' || r.run || ': ' || coalesce(c.scenarios, 0)::varchar || ' scenarios and '
               || coalesce(c.modes, 0)::varchar || ' modes in '
               || coalesce({_TABLE_OF.format(task="r.task")}, '{TASKS[SINGLE_AGENT].predictions_table}')
               || ', the run says ' || r.num_scenarios::varchar || ' and ' || r.num_modes::varchar
        from runs r left join counted c on c.run = r.run and c.task = coalesce(r.task, '{SINGLE_AGENT}')
        where coalesce(c.scenarios, 0) != r.num_scenarios or coalesce(c.modes, 0) != r.num_modes
        union all
        select 'run ' || r.run || ': a ' || coalesce(r.task, '{SINGLE_AGENT}') || ' run with '
               || c.scenarios::varchar || ' scenarios of rows in ' || c.predictions_table
        from runs r join counted c on c.run = r.run and c.task != coalesce(r.task, '{SINGLE_AGENT}')
        order by 1
        """,
    ),
    Check(
        "joint_modes",
        "in a multi-agent run every track of a scenario has the same joint modes, each with one probability "
        "shared by all its tracks, and the modes' probabilities sum to 1",
        """
        with modes as (
            select run, scenario_id, mode, count(*) as tracks, min(probability) as p_min, max(probability) as p_max
            from """ + _JOINT_ROWS + """ group by run, scenario_id, mode
        ),
        per_scenario as (
            select run, scenario_id, min(tracks) as fewest, max(tracks) as most,
                   max(p_max - p_min) as spread, sum(p_min) as total
            from modes group by run, scenario_id
        )
        select 'run ' || run || ', scenario ' || scenario_id || ': '
               || case when fewest != most
                       then 'its joint modes have ' || fewest::varchar || ' to ' || most::varchar
                            || ' tracks; every mode must forecast every track'
                       when spread > {tolerance_probability}
                       then 'a joint mode has different probabilities on its tracks'' rows'
                       else 'its joint modes'' probabilities sum to ' || round(total, 6)::varchar || ', not 1' end
        from per_scenario
        where fewest != most or spread > {tolerance_probability} or abs(total - 1) > {tolerance_probability}
        order by run, scenario_id
        """,
    ),
    *(_error_check(task) for task in TASKS.values()),
    Check(
        "coordinates_in_bound",
        f"every position stored (object_states, lane_segments' boundaries and centerlines, the ground truth, each "
        f"task's forecasts) "
        f"is finite and within {_BOUND_TEXT} (fmae_eval/constants.py MAX_ABS_COORDINATE_M)",
        f"""
        select description from (
        {_COORDINATES}
        ) t (k1, k2, description)
        order by k1, k2
        """,
    ),
    Check(
        "forecast_probabilities",
        "every stored forecast probability is finite and within [0, 1], and each run's modes (joint worlds) of a "
        f"scenario have probabilities summing to 1 within {PROBABILITY_SUM_TOLERANCE:g}",
        f"""
        select description from (
        {_PROBABILITIES}
        ) t (k1, k2, description)
        order by k1, k2
        """,
    ),
    Check(
        "finite_errors",
        "every stored per-mode error (ade_m / fde_m of each task's forecasts) is finite where it is not null",
        f"""
        select description from (
        {_ERRORS}
        ) t (k1, k2, description)
        order by k1, k2
        """,
    ),
    *(_feature_check(features) for features in FEATURE_TASKS.values()),
    Check(
        "drivable_areas",
        "every drivable_areas polygon belongs to an ingested scenario, once per (scenario, area_index), with "
        f"rings of at least 3 vertices, x and y of equal length, finite and within {_BOUND_TEXT}",
        f"""
        with rings as (
            select scenario_id, area_index, x, y, 'its exterior ring' as ring from drivable_areas
            union all
            select scenario_id, area_index, unnest(holes_x), unnest(holes_y), 'a hole' from drivable_areas
        ),
        bad as (
            select scenario_id, area_index, 'drivable area ' || area_index::varchar || ': ' || ring || ' has '
                   || case when len(x) != len(y) then 'x and y lists of different lengths'
                           when len(x) < 3 then len(x)::varchar || ' vertices (a polygon needs 3)'
                           else 'a vertex that is not finite or not within {_BOUND_TEXT}' end as what
            from rings
            where len(x) != len(y) or len(x) < 3
               or not list_bool_and(list_transform(x, lambda v: isfinite(v) and abs(v) < {MAX_ABS_COORDINATE_M}))
               or not list_bool_and(list_transform(y, lambda v: isfinite(v) and abs(v) < {MAX_ABS_COORDINATE_M}))
            union all
            select scenario_id, min(area_index), count(*)::varchar || ' rows share drivable area_index '
                   || area_index::varchar
            from drivable_areas group by scenario_id, area_index having count(*) > 1
            union all
            select d.scenario_id, min(d.area_index), 'drivable areas of a scenario that is not in scenarios'
            from drivable_areas d anti join scenarios s using (scenario_id) group by d.scenario_id
        )
        select 'scenario ' || scenario_id || ': ' || what || '; re-ingest it with --replace'
        from bad order by scenario_id, area_index
        """,
    ),
    Check(
        "finished_trainings",
        "a finished training has one train_epochs row per completed epoch",
        """
        with counted as (select run_name as name, count(*) as epochs from train_epochs group by run_name)
        select 'training ' || t.name || ': finished with ' || coalesce(t.epochs_completed, 0)::varchar
               || ' epochs completed but ' || coalesce(c.epochs, 0)::varchar || ' train_epochs rows'
        from train_runs t left join counted c using (name)
        where t.status = 'finished' and coalesce(c.epochs, 0) != coalesce(t.epochs_completed, 0)
        order by t.name
        """,
    ),
)


def _format(check: Check) -> str:
    differs = {"differs_fde": _differs("p.fde_m", "f.fde_m"), "differs_ade": _differs("p.ade_m", "f.ade_m")}
    return check.query.format(**{k: v.format(tolerance=ERROR_TOLERANCE_M) for k, v in differs.items()},
                              **{f"errors_{t.predictions_table}": sql.prediction_errors(t) for t in TASKS.values()},
                              tolerance=ERROR_TOLERANCE_M, tolerance_probability=PROBABILITY_TOLERANCE)


def _abandoned_trainings(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Trainings marked running whose recorded process (on this host) is gone."""
    columns = {r[0] for r in con.execute("describe train_runs").fetchall()}
    if not {"holder_pid", "holder_host"} <= columns:
        return []
    rows = con.execute("select name, run_dir, holder_pid, holder_host from train_runs where status = 'running' "
                       "order by name").fetchall()
    found = []
    for name, run_dir, pid, host in rows:
        if holder_gone(pid, host):
            held = f"PID {pid} is gone" if pid is not None else "no process is recorded"
            found.append(f"training {name}: marked running but {held}; continue it with the same command and "
                         f"--resume (run folder {run_dir})")
    return found


def _stale_drivable_flags(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Forecast rows whose stored leaves_drivable differs from a fresh computation against the current
    drivable areas (fmae_eval/scoring.py), one line per run and scenario."""
    # a scenario without drivable areas: its flags must be null (no forecast read for that)
    found = [f"run {run}, scenario {scenario}: {n} modes' leaves_drivable are set but the scenario has no drivable "
             "area (unknown); re-run fmae predict (or fmae ingest --replace the scenario again)"
             for run, scenario, n in con.execute(
                 "select run, scenario_id, count(*) from predictions where leaves_drivable is not null and "
                 "scenario_id not in (select scenario_id from drivable_areas) group by run, scenario_id "
                 "order by run, scenario_id").fetchall()]
    rows, fresh = fresh_drivable_flags(con, "scenario_id in (select scenario_id from drivable_areas)")
    if not rows.num_rows:
        return found
    stored = np.array([np.nan if v is None else float(v) for v in rows.column("leaves_drivable").to_pylist()])
    differs = (np.isnan(stored) != np.isnan(fresh)) | (~np.isnan(stored) & ~np.isnan(fresh) & (stored != fresh))
    runs, scenarios = rows.column("run").to_pylist(), rows.column("scenario_id").to_pylist()
    counted: dict[tuple[str, str], int] = {}
    for i in np.flatnonzero(differs).tolist():
        counted[(runs[i], scenarios[i])] = counted.get((runs[i], scenarios[i]), 0) + 1
    return found + [f"run {run}, scenario {scenario}: {n} modes' leaves_drivable differ from the scenario's current "
                    "drivable areas; re-run fmae predict (or fmae ingest --replace the scenario again)"
                    for (run, scenario), n in sorted(counted.items())]


def _stale_displacements(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Forecast rows whose stored per-step displacement_m (schemas/046_step_displacements.sql) differs from a
    fresh computation against the current ground truth (or is missing), for every task that stores it
    (Task.step_displacements), one line per run and scenario."""
    found: list[str] = []
    for task in TASKS.values():
        if not task.step_displacements:
            continue
        table = task.predictions_table
        rows = con.execute(f"""
            with staged_predictions as (
                select run, scenario_id, track_id, mode, probability, x, y from {table}
            ),
            fresh as ({sql.prediction_errors(task)})
            select p.run, p.scenario_id, count(*)
            from {table} p join fresh f using (run, scenario_id, track_id, mode)
            where (p.displacement_m is null) != (f.displacement_m is null)
               or len(p.displacement_m) != len(f.displacement_m)
               or coalesce(list_bool_or(list_transform(list_zip(p.displacement_m, f.displacement_m),
                      lambda d: {_differs("d[1]", "d[2]").format(tolerance=ERROR_TOLERANCE_M)})), false)
            group by p.run, p.scenario_id
            order by p.run, p.scenario_id
        """).fetchall()
        found += [f"run {run}, scenario {scenario}: {n} {task.forecast_word}s' per-step displacements (displacement_m, "
                  "read by the horizons metrics) are missing or differ from the current ground truth; re-run fmae "
                  "predict (or fmae ingest --replace the scenario again)" for run, scenario, n in rows]
    return found


def _stale_mode_scores(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Forecast rows whose stored per-mode scores (schemas/047_mode_scores.sql: what the metric families read
    of each mode) differ from a fresh computation against the current ground truth and object states (or
    are missing), for every task that stores some (Task.mode_scores), one line per run, scenario and score."""
    found: list[str] = []
    for task in TASKS.values():
        scores = task_scores(task)
        if not scores:
            continue
        stage_rows(con, task)
        try:
            for score in scores:
                fresh, parameters = fresh_scores(task, score)
                rows = con.execute(f"""
                    select p.run, p.scenario_id, count(*)
                    from {task.predictions_table} p join ({fresh}) f using (run, scenario_id, track_id, mode)
                    where p.{score.column} is distinct from f.value
                    group by p.run, p.scenario_id
                    order by p.run, p.scenario_id
                """, parameters).fetchall()
                found += [f"run {run}, scenario {scenario}: {n} {task.forecast_word}s' {score.column} ({score.description}) "
                          "is missing or differs from the current ground truth; re-run fmae predict (or fmae ingest "
                          "--replace the scenario again)" for run, scenario, n in rows]
        finally:
            con.execute(f"drop table if exists {SCORED_MODES}")
    return found


PYTHON_CHECKS: tuple[tuple[str, str, Callable[[duckdb.DuckDBPyConnection], list[str]]], ...] = (
    ("running_trainings", "a training marked running is held by a live process", _abandoned_trainings),
    ("drivable_flags_current", "every stored predictions.leaves_drivable is the one against the scenario's current "
     "drivable areas (null where it has none)", _stale_drivable_flags),
    ("prediction_displacements_current", "every stored per-step displacement (predictions.displacement_m) is the "
     "one against the current ground truth", _stale_displacements),
    ("mode_scores_current", "every stored per-mode score the metric families read (predictions.overlaps_agents, "
     "map_matched; joint_predictions.collides) is the one against the current ground truth", _stale_mode_scores),
)


# what no writer may store, whoever wrote it: a part database fmae merge copies is vetted with these
PLAUSIBILITY_CHECKS = ("coordinates_in_bound", "forecast_probabilities", "finite_errors")


def implausible(con: duckdb.DuckDBPyConnection) -> list[Violation]:
    """The violations of PLAUSIBILITY_CHECKS alone (values the run store and the ingest writer refuse)."""
    violations: list[Violation] = []
    for check in CHECKS:
        if check.name in PLAUSIBILITY_CHECKS:
            violations += _capped(check.name, [row[0] for row in con.execute(_format(check)).fetchall()])
    return violations


def check_database(con: duckdb.DuckDBPyConnection) -> tuple[list[Violation], int]:
    """All violations (at most SHOWN_PER_CHECK listed per check, then a count) and the number of checks run."""
    violations: list[Violation] = []
    for check in CHECKS:
        details = [row[0] for row in con.execute(_format(check)).fetchall()]
        violations += _capped(check.name, details)
    for name, _, run in PYTHON_CHECKS:
        violations += _capped(name, run(con))
    return violations, len(CHECKS) + len(PYTHON_CHECKS)


def _capped(name: str, details: list[str]) -> list[Violation]:
    shown = [Violation(name, d) for d in details[:SHOWN_PER_CHECK]]
    if len(details) > SHOWN_PER_CHECK:
        shown.append(Violation(name, f"... and {len(details) - SHOWN_PER_CHECK} more"))
    return shown


def descriptions() -> list[tuple[str, str]]:
    """(name, what it checks) of every check, for --help and the README."""
    return [(c.name, c.description) for c in CHECKS] + [(n, d) for n, d, _ in PYTHON_CHECKS]
