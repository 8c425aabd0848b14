"""Challenge submission files in and out: LAYOUTS, one per task (`Task.submission_layout`).

WOMD's (the MotionChallengeSubmission proto) is fmae_eval/exports/womd_submission.py. The two
Argoverse 2 tasks use av2's one layout: a row per scenario, track and forecast with the columns
SUBMISSION_COLUMNS. Single-agent: the focal track's rows only, up to 6, probabilities summing to
1. Multi-agent (the AV2 multi-agent challenge, av2's ChallengeSubmission holding per scenario
one probability vector for all its tracks): every scored track (category 2 or 3 at the current
step) has the same number K <= 6 of rows, world k of each track being its k-th row and the
worlds' probabilities repeated on every track's rows; they sum to 1. av2's from_parquet pairs
the tracks' rows by sorting them by probability, which agrees with row order when every track
lists its worlds in the same order, as fmae writes them and the import requires.
"""

from __future__ import annotations

from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, XY
from fmae_eval.constants import AV2_MAX_SCORED_MODES as MAX_MODES
from fmae_eval.database.db import refuse_database_overwrite
from fmae_eval.database.transaction import registered
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.exports.submission_layout import SubmissionLayout, SubmissionProblem
from fmae_eval.files import atomic_write, check_regular
from fmae_eval.predict.store import predictions_table
from fmae_eval.tasks import SINGLE_AGENT, TASKS, get_task, named_part

SUBMISSION_COLUMNS: tuple[str, ...] = (
    "scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y",
)
SHOWN_ROW_NUMBERS = 10  # row numbers named in a rejection

# The submitted rows with their columns typed (reads staged_submission, whose row_number column
# is the row's place in the file), and the checks every row of a scenario must pass; both tasks'
# checks below start from them.
_SUBMITTED_ROWS = """with rows as (
    select
        row_number,
        scenario_id::varchar as scenario_id,
        track_id::varchar as track_id,
        probability::double as probability,
        predicted_trajectory_x as px,
        predicted_trajectory_y as py
    from staged_submission
)"""
_ROW_CHECKS = f"""    bool_and(s.scenario_id is not null) as known,
    bool_or(r.track_id is null) as null_track_id,
    bool_or(r.probability is null) as null_probability,
    bool_or(r.px is null or r.py is null) as null_trajectory,
    bool_or(list_count(r.px) < len(r.px) or list_count(r.py) < len(r.py)) as null_points,
    bool_and(isfinite(r.probability) and r.probability >= 0 and r.probability <= 1) as probabilities_valid,
    bool_and(len(r.px) = {AV2_FUTURE_NUM_TIMESTEPS} and len(r.py) = {AV2_FUTURE_NUM_TIMESTEPS}) as shapes_valid,
    bool_and(list_bool_and(list_transform(r.px, lambda v: isfinite(v)))
             and list_bool_and(list_transform(r.py, lambda v: isfinite(v)))) as values_finite,
    min(len(r.px)) as min_len,
    max(len(r.px)) as max_len,"""

# One row per submitted scenario with every check the import makes (rows of a NULL scenario id
# form one group); reads staged_submission, whose row_number column is the row's place in the file.
_CHECK_SQL = f"""
{_SUBMITTED_ROWS}
select
    r.scenario_id,
    count(*) as modes,
    count(distinct r.track_id) as tracks,
    any_value(r.track_id) as track_id,
    any_value(s.focal_track_id) as focal_track_id,
    sum(r.probability) as probability_sum,
{_ROW_CHECKS}
    list(r.row_number order by r.row_number) as row_numbers
from rows r
left join scenarios s on s.scenario_id = r.scenario_id
group by r.scenario_id
order by r.scenario_id
"""


# The multi-agent checks, one row per submitted scenario: world = the row's place among its track's
# rows; the scored tracks are those of category 2 or 3 at the current step.
_JOINT_CHECK_SQL = f"""
{_SUBMITTED_ROWS},

numbered as (
    select *, (row_number() over (partition by scenario_id, track_id order by row_number) - 1)::integer as world
    from rows
),

scored as (
    select scenario_id, list(track_id order by track_id) as scored_tracks
    from object_states
    where timestep = av2_current_timestep() and object_category in (2, 3)
      and scenario_id in (select scenario_id from rows)
    group by scenario_id
),

worlds as (
    select scenario_id, world, min(probability) as p_min, max(probability) as p_max
    from numbered
    group by scenario_id, world
),

per_track as (
    select scenario_id, min(forecasts) as fewest, max(forecasts) as most
    from (select scenario_id, track_id, count(*) as forecasts from numbered group by scenario_id, track_id)
    group by scenario_id
),

per_scenario_worlds as (
    select w.scenario_id, count(*) as modes, any_value(t.fewest) as fewest, any_value(t.most) as most,
           bool_and(w.p_min = w.p_max) as shared, sum(w.p_min) as probability_sum
    from worlds w
    join per_track t using (scenario_id)
    group by w.scenario_id
)

select
    r.scenario_id,
    any_value(w.modes) as modes,
    any_value(w.fewest) as fewest,
    any_value(w.most) as most,
    any_value(w.shared) as shared,
    any_value(w.probability_sum) as probability_sum,
    list(distinct r.track_id order by r.track_id) filter (where r.track_id is not null) as tracks,
    any_value(g.scored_tracks) as scored_tracks,
{_ROW_CHECKS}
    list(r.row_number order by r.row_number) as row_numbers,
    list(r.world order by r.row_number) as worlds
from numbered r
left join scenarios s on s.scenario_id = r.scenario_id
left join scored g on g.scenario_id = r.scenario_id
left join per_scenario_worlds w on w.scenario_id = r.scenario_id
group by r.scenario_id
order by r.scenario_id
"""
SHOWN_TRACKS = 3  # track ids a rejection names


def _tracks(ids: list[str]) -> str:
    more = f" and {len(ids) - SHOWN_TRACKS} more" if len(ids) > SHOWN_TRACKS else ""
    return ", ".join(ids[:SHOWN_TRACKS]) + more


def _problem(row: dict, task: str = SINGLE_AGENT) -> str | None:
    # NULLs first: SQL's aggregates and list functions skip them, so the checks below would not see them
    if row["scenario_id"] is None:
        numbers = row["row_numbers"]
        shown = ", ".join(str(n) for n in numbers[:SHOWN_ROW_NUMBERS])
        more = f" and {len(numbers) - SHOWN_ROW_NUMBERS} more" if len(numbers) > SHOWN_ROW_NUMBERS else ""
        return f"NULL scenario_id in rows {shown}{more} (counted from 0)"
    for column, flag in (("track_id", "null_track_id"), ("probability", "null_probability"),
                         ("predicted_trajectory_x/y", "null_trajectory")):
        if row[flag]:
            return f"NULL {column}"
    if row["null_points"]:
        return "NULL points inside a trajectory"
    if not row["known"]:
        return "unknown scenario id (not in the scenarios table); ingest it first"
    reason = LAYOUTS[get_task(task).submission_layout].problem(row)
    if reason is not None:
        return reason
    if row["modes"] > MAX_MODES:
        return f"{row['modes']} forecasts; at most {MAX_MODES} per scenario"
    if not row["shapes_valid"]:
        return f"trajectories of {row['min_len']}..{row['max_len']} steps; expected {AV2_FUTURE_NUM_TIMESTEPS}"
    if not row["values_finite"]:
        return "non-finite trajectory values"
    if not row["probabilities_valid"]:
        return "probabilities must be finite and within [0, 1]"
    if not np.isclose(1.0, row["probability_sum"]):  # av2's ChallengeSubmission rule
        return f"probabilities sum to {row['probability_sum']:.6f}, not 1"
    return None


def _focal_problem(row: dict) -> str | None:
    """The single-agent rule: the focal track's forecasts only."""
    if row["tracks"] != 1 or row["track_id"] != row["focal_track_id"]:
        return f"forecasts must be for the focal track {row['focal_track_id']} only"
    return None


def _joint_problem(row: dict) -> str | None:
    """The multi-agent rules: the scored tracks exactly, the same worlds on each, one probability per world."""
    scored, given = row["scored_tracks"] or [], row["tracks"] or []
    missing = sorted(set(scored) - set(given))
    extra = sorted(set(given) - set(scored))
    if not scored:
        return "the scenario has no scored track (category 2 or 3 at the current step) to forecast"
    if missing:
        return f"no forecast for scored track(s) {_tracks(missing)}; every scored track must be forecast"
    if extra:
        return f"track(s) {_tracks(extra)} are not scored tracks of the scenario; forecast the scored tracks only"
    if row["fewest"] != row["most"]:
        return (f"tracks have {row['fewest']} to {row['most']} forecasts; every scored track needs one per joint "
                "world (the same number)")
    if not row["shared"]:
        return ("the k-th forecasts of the tracks have different probabilities; world k's probability must be "
                "repeated on every track's k-th row")
    return None


def read_submission(
    con: duckdb.DuckDBPyConnection, path: Path, task: str = SINGLE_AGENT
) -> tuple[pa.Table, list[SubmissionProblem]]:
    """The valid scenarios of a submission file of `task`'s layout as prediction rows, and a problem per
    invalid one. Nothing is written: every check happens here, so the rows returned can be written as
    they are."""
    return LAYOUTS[get_task(task).submittable().submission_layout].read(con, path, task)


def _read_av2(
    con: duckdb.DuckDBPyConnection, path: Path, task: str = SINGLE_AGENT
) -> tuple[pa.Table, list[SubmissionProblem]]:
    """The valid scenarios of an av2 ChallengeSubmission parquet as prediction rows, and a problem per invalid one.

    Single-agent: modes are numbered in file order within each scenario. Multi-agent (rows for
    joint_predictions): a track's k-th row in file order is joint mode k. NULLs are checked too.
    """
    layout = LAYOUTS[get_task(task).submittable().submission_layout]
    try:
        check_regular(path)  # a FIFO or a device would block the read, or never end
        table = pq.read_table(path)
    except Exception as exc:
        raise FmaeError(f"{path}: not a readable parquet file ({first_line(exc)})") from exc
    missing = [c for c in SUBMISSION_COLUMNS if c not in table.column_names]
    if missing:
        raise FmaeError(f"{path}: missing columns {', '.join(missing)}; expected the av2 ChallengeSubmission layout")
    table = table.select(list(SUBMISSION_COLUMNS))
    if table.num_rows == 0:  # av2 writes an empty submission with untyped (null) columns
        return predictions_table([], [], np.zeros((0, 0, AV2_FUTURE_NUM_TIMESTEPS, XY)), np.zeros((0, 0))), []
    numbered = table.append_column("row_number", pa.array(np.arange(table.num_rows, dtype=np.int64)))
    try:
        with registered(con, staged_submission=numbered):
            checks = con.sql(layout.check_sql).to_arrow_table().to_pylist()
    except duckdb.Error as exc:
        raise FmaeError(f"{path}: unexpected column types ({first_line(exc)})") from exc
    problems: list[SubmissionProblem] = []
    keep: list[int] = []
    modes: list[int] = []
    for row in checks:
        reason = _problem(row, task)
        if reason is None:
            keep.extend(row["row_numbers"])
            modes.extend(layout.modes(row))
        else:
            problems.append(SubmissionProblem(row["scenario_id"], reason))
    taken = table.take(pa.array(keep, pa.int64()))

    def steps(column: str) -> pa.FixedSizeListArray:
        values = pa.array(taken.column(column).combine_chunks().flatten(), pa.float64())
        return pa.FixedSizeListArray.from_arrays(values, AV2_FUTURE_NUM_TIMESTEPS)

    rows = pa.table(
        {
            "scenario_id": taken.column("scenario_id").cast(pa.string()),
            "track_id": taken.column("track_id").cast(pa.string()),
            "mode": pa.array(modes, pa.int8()),
            "probability": taken.column("probability").cast(pa.float64()),
            "x": steps("predicted_trajectory_x"),
            "y": steps("predicted_trajectory_y"),
        }
    )
    return rows, problems


def write_submission(con: duckdb.DuckDBPyConnection, run: str, out: Path, task: str = SINGLE_AGENT,
                     force: bool = False) -> int:
    """Writes run `run` as a submission file of `task`'s layout (atomically); returns scenarios written.
    An `out` that is an existing DuckDB database is refused unless `force`. FmaeError when the run is
    of another task."""
    refuse_database_overwrite(Path(out), force=force)
    found = con.execute("select coalesce(task, ?) from runs where run = ?", [SINGLE_AGENT, run]).fetchall()
    if found and found[0][0] != task:
        raise FmaeError(f"run {run} is a {found[0][0]} run, not {task}; export it with --task {found[0][0]}")
    return LAYOUTS[get_task(task).submittable().submission_layout].write(con, run, Path(out), task)


def _write_av2(con: duckdb.DuckDBPyConnection, run: str, out: Path, task: str) -> int:
    """Run `run` as an av2 challenge submission parquet. A multi-agent run: each scored track's rows in
    joint-mode order (the layout av2's ChallengeSubmission.to_parquet writes)."""
    spec = get_task(task)
    table = con.sql(
        "select scenario_id, track_id, probability, x::double[] as predicted_trajectory_x, "
        "y::double[] as predicted_trajectory_y from "
        + f"{spec.predictions_table} where run = $run order by {LAYOUTS[spec.submission_layout].order}",
        params={"run": run},
    ).to_arrow_table()
    if table.num_rows == 0:
        raise FmaeError(f"run {run} has no predictions to export")
    atomic_write(out, lambda tmp: pq.write_table(table, tmp))
    return len(set(table.column("scenario_id").to_pylist()))


_AV2_LAYOUTS: dict[str, SubmissionLayout] = {
    # modes numbered in file order within each scenario
    "focal": SubmissionLayout(_read_av2, _write_av2, _CHECK_SQL, _focal_problem,
                              lambda row: range(len(row["row_numbers"])), "scenario_id, mode"),
    # a track's k-th row in file order is joint world k
    "joint": SubmissionLayout(_read_av2, _write_av2, _JOINT_CHECK_SQL, _joint_problem, lambda row: row["worlds"],
                              "scenario_id, track_id, mode"),
}


def _task_layout(name: str) -> SubmissionLayout:
    """The layout a task names that is not one of av2's: the LAYOUT of its own module,
    fmae_eval/exports/NAME_submission.py (WOMD's MotionChallengeSubmission proto: womd_submission.py)."""
    return named_part(f"fmae_eval.exports.{name}_submission", "LAYOUT", SubmissionLayout)


LAYOUTS: dict[str, SubmissionLayout] = {
    **_AV2_LAYOUTS,
    **{name: _task_layout(name) for name in dict.fromkeys(t.submission_layout for t in TASKS.values())
       if name and name not in _AV2_LAYOUTS},
}
"""Task.submission_layout -> its layout: av2's two (focal, joint), then each task's own (womd)."""
