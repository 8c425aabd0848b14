"""Argoverse 2 challenge submission files (the av2 API's ChallengeSubmission parquet) in and out."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, XY
from fmae_eval.db import registered
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.files import atomic_write
from fmae_eval.predict.store import predictions_table

SUBMISSION_COLUMNS: tuple[str, ...] = (
    "scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y",
)
MAX_MODES = 6

# One row per submitted scenario with every check the import makes; reads staged_submission.
_CHECK_SQL = f"""
with rows as (
    select
        row_number() over () - 1 as row_number,
        scenario_id::varchar as scenario_id,
        track_id::varchar as track_id,
        probability::double as probability,
        predicted_trajectory_x as px,
        predicted_trajectory_y as py
    from staged_submission
)
select
    r.scenario_id,
    count(*) as modes,
    count(distinct r.track_id) as tracks,
    any_value(r.track_id) as track_id,
    any_value(s.focal_track_id) as focal_track_id,
    bool_and(s.scenario_id is not null) as known,
    sum(r.probability) as probability_sum,
    bool_and(isfinite(r.probability) and r.probability >= 0 and r.probability <= 1) as probabilities_valid,
    bool_and(len(r.px) = {AV2_FUTURE_NUM_TIMESTEPS} and len(r.py) = {AV2_FUTURE_NUM_TIMESTEPS}) as shapes_valid,
    bool_and(list_bool_and(list_transform(r.px, lambda v: isfinite(v)))
             and list_bool_and(list_transform(r.py, lambda v: isfinite(v)))) as values_finite,
    min(len(r.px)) as min_len,
    max(len(r.px)) as max_len,
    list(r.row_number order by r.row_number) as row_numbers
from rows r
left join scenarios s on s.scenario_id = r.scenario_id
group by r.scenario_id
order by r.scenario_id
"""


@dataclass(frozen=True)
class SubmissionProblem:
    scenario_id: str
    reason: str


def _problem(row: dict) -> str | None:
    if not row["known"]:
        return "unknown scenario id (not in the scenarios table); ingest it first"
    if row["tracks"] != 1 or row["track_id"] != row["focal_track_id"]:
        return f"forecasts must be for the focal track {row['focal_track_id']} only"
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


def read_submission(
    con: duckdb.DuckDBPyConnection, path: Path
) -> tuple[pa.Table, list[SubmissionProblem]]:
    """The valid scenarios of a submission file as prediction rows, and a problem per invalid one.

    Modes are numbered in file order within each scenario.
    """
    try:
        table = pq.read_table(path)
    except Exception as exc:
        raise FmaeError(f"{path}: not a readable parquet file ({first_line(exc)})") from exc
    missing = [c for c in SUBMISSION_COLUMNS if c not in table.column_names]
    if missing:
        raise FmaeError(f"{path}: missing columns {', '.join(missing)}; expected the av2 ChallengeSubmission layout")
    table = table.select(list(SUBMISSION_COLUMNS))
    if table.num_rows == 0:  # av2 writes an empty submission with untyped (null) columns
        return predictions_table([], [], np.zeros((0, 0, AV2_FUTURE_NUM_TIMESTEPS, XY)), np.zeros((0, 0))), []
    try:
        with registered(con, staged_submission=table):
            checks = con.sql(_CHECK_SQL).to_arrow_table().to_pylist()
    except duckdb.Error as exc:
        raise FmaeError(f"{path}: unexpected column types ({first_line(exc)})") from exc
    problems, keep, modes = [], [], []
    for row in checks:
        reason = _problem(row)
        if reason is None:
            keep.extend(row["row_numbers"])
            modes.extend(range(len(row["row_numbers"])))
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


def write_submission(con: duckdb.DuckDBPyConnection, run: str, out: Path) -> int:
    """Writes run `run` as an av2 challenge submission parquet (atomically); returns scenarios written."""
    table = con.sql(
        "select scenario_id, track_id, probability, x::double[] as predicted_trajectory_x, "
        "y::double[] as predicted_trajectory_y from predictions where run = $run order by scenario_id, mode",
        params={"run": run},
    ).to_arrow_table()
    if table.num_rows == 0:
        raise FmaeError(f"run {run} has no predictions to export")
    atomic_write(out, lambda tmp: pq.write_table(table, tmp))
    return len(set(table.column("scenario_id").to_pylist()))
