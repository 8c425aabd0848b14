"""Writing a prediction run: all of its rows in one transaction, replacing a run of the same name.

An interrupted run leaves nothing visible under its name: the old rows (if any) are deleted
and the new ones inserted in the same transaction, so readers see the old run or the new one.
A run is only ever replaced by one with at least one scenario: with nothing to write, the old
run stays and `EmptyRunError` says so. A scenario with a non-finite (or missing) probability or
position is never written, whoever the writer (predict, imports, ensembles, merged parts): it
would make every aggregate of its run NaN; nor is one with a probability outside [0, 1], modes
whose probabilities do not sum to 1, or a position beyond MAX_ABS_COORDINATE_M
(fmae_eval/constants.py: a unit or frame error that would make its distance metrics inf).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fmae_eval import sql
from fmae_eval.constants import (
    AV2_FUTURE_NUM_TIMESTEPS,
    COORDINATE_BOUND_TEXT,
    MAX_ABS_COORDINATE_M,
    PROBABILITY_SUM_TOLERANCE,
)
from fmae_eval.database.mode_scores import score_modes
from fmae_eval.database.transaction import registered, transaction
from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure, record_failures
from fmae_eval.narrow import sql_type_name
from fmae_eval.scoring import DRIVABLE_PREDICTIONS, score_drivable
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, TASKS, Task
from fmae_eval.version import __version__

PREDICTION_COLUMNS: tuple[str, ...] = ("scenario_id", "track_id", "mode", "probability", "x", "y")
PART_SCHEMA = pa.schema([
    ("scenario_id", pa.string()), ("track_id", pa.string()), ("mode", pa.int8()), ("probability", pa.float64()),
    ("x", pa.list_(pa.float64())), ("y", pa.list_(pa.float64())),
])  # PREDICTION_COLUMNS as every staged part stores them (model and cv forecasts alike; fmae_eval.predict.staging)
NAMED_REJECTIONS = 5  # scenario ids a one-line note names


@dataclass(frozen=True)
class RunInfo:
    """A run's row in `runs`: name, kind, checkpoint, model config and task; raises ValueError for an unknown task."""
    run: str
    kind: str  # 'checkpoint', 'cv' or 'submission'
    checkpoint_path: str | None = None
    checkpoint_sha256: str | None = None
    model_config: dict | None = None
    task: str = SINGLE_AGENT  # a key of TASKS: its predictions_table holds the run's rows

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; expected one of {sorted(TASKS)}")


@dataclass(frozen=True)
class RunWrite:
    """What `store_run` did: the scenarios written and those left out (recorded in ingest_errors)."""

    scenarios: int
    rejected: tuple[IngestFailure, ...]

    def rejection_note(self, run: str) -> str:
        """One line naming the scenarios left out of `run`, with the first reason."""
        return (f"note: {len(self.rejected)} scenario(s) left out of run {run}: {_naming(self.rejected)}; "
                f"recorded in ingest_errors (stage {self.rejected[0].stage})")


class EmptyRunError(FmaeError):
    """Nothing valid to write: the run of that name (if any) is left as it was. The rejections
    (in `rejected`) are recorded in ingest_errors all the same."""

    exit_code = 1

    def __init__(self, message: str, rejected: Sequence[IngestFailure]) -> None:
        super().__init__(message)
        self.rejected = tuple(rejected)


def failure_stage(kind: str) -> str:
    """The ingest_errors stage of a run's rejected scenarios."""
    return {"submission": "import_submission", "ros2": "import_ros2_predictions"}.get(kind, "predict")


def _naming(rejected: Sequence[IngestFailure]) -> str:
    ids = [str(f.scenario_id) for f in rejected]
    more = f" and {len(ids) - NAMED_REJECTIONS} more" if len(ids) > NAMED_REJECTIONS else ""
    return f"{', '.join(ids[:NAMED_REJECTIONS])}{more} (first reason: {rejected[0].error})"


def _plausible_steps(column: pa.ChunkedArray, steps: int = AV2_FUTURE_NUM_TIMESTEPS) -> tuple[np.ndarray, np.ndarray]:
    """(R,) per row: whether its trajectory is `steps` finite values (the task's future steps; NULLs are
    not), and whether those also lie within MAX_ABS_COORDINATE_M."""
    array = column.combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(array), 0).to_numpy()
    values = pc.list_flatten(array).to_numpy(zero_copy_only=False)
    finite = np.isfinite(values)
    bounded = np.abs(values) < MAX_ABS_COORDINATE_M
    if (lengths == steps).all():
        return finite.reshape(-1, steps).all(axis=1), bounded.reshape(-1, steps).all(axis=1)
    row_of_value = np.repeat(np.arange(len(lengths)), lengths)
    whole = lengths == steps
    non_finite = np.bincount(row_of_value[~finite], minlength=len(lengths))
    unbounded = np.bincount(row_of_value[~bounded], minlength=len(lengths))
    return whole & (non_finite == 0), whole & (unbounded == 0)


def _probability_sums(rows: pa.Table, per_track: bool = False) -> dict[str, float]:
    """Per scenario of `rows` (scenario_id, track_id, mode, probability), the sum of its modes' probabilities
    (a joint mode's is on each of its tracks' rows: counted once), where it is not 1 within
    PROBABILITY_SUM_TOLERANCE. `per_track`: each track's modes are its own (marginal forecasts, Task.joint
    False): the sum of each track's (a scenario with one off is named)."""
    if rows.num_rows == 0:
        return {}
    keys = ["scenario_id", "track_id"] if per_track else ["scenario_id"]
    per_mode = rows.group_by([*keys, "mode"]).aggregate([("probability", "min")])
    sums = per_mode.group_by(keys).aggregate([("probability_min", "sum")])
    total = sums.column("probability_min_sum").to_numpy()
    off = ~(np.abs(total - 1.0) <= PROBABILITY_SUM_TOLERANCE)
    ids = sums.column("scenario_id").to_pylist()
    return {ids[i]: float(total[i]) for i in np.flatnonzero(off)}


def _implausible(rows: pa.Table, info: RunInfo, whole: bool = True) -> tuple[pa.Table, list[IngestFailure]]:
    """`rows` without the scenarios the store refuses, and a failure for each of those: a NaN,
    infinite or missing probability or position, a probability outside [0, 1], a position beyond
    MAX_ABS_COORDINATE_M, or (`whole`: the rows hold every row of their scenarios) modes whose
    probabilities do not sum to 1."""
    if rows.num_rows == 0:
        return rows, []
    probability = rows.column("probability").to_numpy()  # NULL -> NaN
    probability_finite = np.isfinite(probability)
    probability_ok = probability_finite & (probability >= 0.0) & (probability <= 1.0)
    steps = TASKS[info.task].future_steps
    x_finite, x_bounded = _plausible_steps(rows.column("x"), steps)
    y_finite, y_bounded = _plausible_steps(rows.column("y"), steps)
    finite = x_finite & y_finite
    bounded = x_bounded & y_bounded
    what: dict[str, str] = {}
    bad_rows = ~(probability_ok & bounded)
    if bad_rows.any():
        ids = rows.column("scenario_id").filter(pa.array(bad_rows)).to_pylist()
        non_finite: dict[str, set[str]] = {}
        for scenario_id, p_finite, xy_finite in zip(ids, probability_finite[bad_rows], finite[bad_rows]):
            parts = non_finite.setdefault(scenario_id, set())
            parts.update(([] if p_finite else ["probabilities"]) + ([] if xy_finite else ["positions"]))
        for scenario_id, p, p_ok, xy_ok in zip(ids, probability[bad_rows], probability_ok[bad_rows],
                                              bounded[bad_rows]):
            if non_finite[scenario_id]:
                what.setdefault(scenario_id, "non-finite forecast: NaN, infinite or missing "
                                             f"{' and '.join(sorted(non_finite[scenario_id]))}")
            elif not p_ok:
                what.setdefault(scenario_id, f"probability {float(p)!r} is outside [0, 1]")
            elif not xy_ok:
                what.setdefault(scenario_id, f"forecast positions beyond the plausible bound {COORDINATE_BOUND_TEXT} "
                                             "(metres in the city frame)")
    if whole:
        marginal = not TASKS[info.task].joint
        for scenario_id, total in _probability_sums(rows.select(["scenario_id", "track_id", "mode", "probability"]),
                                                    marginal).items():
            what.setdefault(scenario_id, f"the modes' probabilities sum to {total:.6g}, not 1")
    if not what:
        return rows, []
    source = info.checkpoint_path or info.kind
    failures = [IngestFailure(source, scenario_id, failure_stage(info.kind), why) for scenario_id, why in what.items()]
    keep = pc.invert(pc.is_in(rows.column("scenario_id"), value_set=pa.array(list(what), pa.string())))
    return rows.filter(keep), failures


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of the file at `path`, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def predictions_table(
    scenario_ids: list[str], track_ids: list[str], xy: np.ndarray, probabilities: np.ndarray
) -> pa.Table:
    """Rows for `predictions` from arrays.

    Args:
        scenario_ids, track_ids: (S,) the scenario and the forecast track of each forecast.
        xy: (S, K, T, 2) world-frame positions of the task's T future steps (Argoverse 2: steps 50..109).
        probabilities: (S, K) mode probabilities.
    """
    num, modes = probabilities.shape
    future = xy.shape[2] if xy.ndim == 4 else AV2_FUTURE_NUM_TIMESTEPS
    if xy.shape != (num, modes, future, 2) or future < 1:
        raise ValueError(f"xy has shape {xy.shape}, expected ({num}, {modes}, future steps, 2)")
    xy = np.ascontiguousarray(xy, dtype=np.float64)

    def steps(values: np.ndarray) -> pa.FixedSizeListArray:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), future)

    return pa.table(
        {
            "scenario_id": pa.array(np.repeat(np.asarray(scenario_ids, dtype=object), modes), pa.string()),
            "track_id": pa.array(np.repeat(np.asarray(track_ids, dtype=object), modes), pa.string()),
            "mode": pa.array(np.tile(np.arange(modes, dtype=np.int8), num)),
            "probability": pa.array(probabilities.reshape(-1).astype(np.float64)),
            "x": steps(xy[..., 0]),
            "y": steps(xy[..., 1]),
        }
    )


def store_run(
    con: duckdb.DuckDBPyConnection, info: RunInfo, rows: pa.Table, rejected: Sequence[IngestFailure] = ()
) -> RunWrite:
    """Replaces run `info.run` with `rows` (columns PREDICTION_COLUMNS) in one transaction.

    `rejected` are scenarios the caller already left out; they are recorded in ingest_errors in
    the same transaction, with the scenarios this write leaves out (source_uri = the checkpoint
    or file, else the run's kind): those with a non-finite (or NULL) probability or position, a
    probability outside [0, 1], a position beyond MAX_ABS_COORDINATE_M (|x|, |y| < 1e7 m), or
    modes whose probabilities do not sum to 1 (within PROBABILITY_SUM_TOLERANCE).
    With no scenario to write the old run stays, the rejections are recorded, and
    `EmptyRunError` is raised.

    Per-mode displacement errors against the focal ground truth are computed on the way in
    (fmae_eval/sql/internal/prediction_errors.sql) and again whenever a re-ingest replaces a
    scenario (`rescore_predictions`), so they never describe an old ground truth.
    """

    rows, refused = _implausible(rows.select(list(PREDICTION_COLUMNS)), info)
    rejected = (*rejected, *refused)
    num_scenarios = pc.count_distinct(rows.column("scenario_id")).as_py()
    if num_scenarios == 0:
        with transaction(con):
            record_failures(con, list(rejected))
        why = ("the input has no forecasts" if not rejected else
               f"all {len(rejected)} scenarios were rejected: {_naming(rejected)}")
        raise EmptyRunError(f"run {info.run}: nothing to write ({why}); an existing run of that name is left as it was",
                            rejected)
    staged = rows.append_column("run", pa.array([info.run] * rows.num_rows, pa.string()))
    num_modes = int(np.max(rows.column("mode").to_numpy()) + 1)
    with transaction(con), registered(con, staged_predictions=staged):
        _replace_run(con, info, num_scenarios, num_modes, rejected)
    return RunWrite(num_scenarios, rejected)


def _replace_run(con: duckdb.DuckDBPyConnection, info: RunInfo, num_scenarios: int, num_modes: int,
                 rejected: Sequence[IngestFailure]) -> None:
    """Inside the caller's transaction: run `info.run` replaced by the rows of the relation
    staged_predictions, in the table of the run's task (a run of the same name of the other task
    is replaced too: one run name, one run)."""

    for table in (t.predictions_table for t in TASKS.values()):
        con.execute(f"delete from {table} where run = ?", [info.run])
    con.execute("delete from runs where run = ?", [info.run])
    con.execute(
        "insert into runs (run, kind, checkpoint_path, checkpoint_sha256, model_config, package_version, "
        "created_at, num_scenarios, num_modes, task) values (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        [
            info.run,
            info.kind,
            info.checkpoint_path,
            info.checkpoint_sha256,
            None if info.model_config is None else json.dumps(info.model_config),
            __version__,
            dt.datetime.now(),
            num_scenarios,
            num_modes,
            info.task,
        ],
    )
    task = TASKS[info.task]
    columns = "run, scenario_id, track_id, mode, probability, x, y, ade_m, fde_m" + (
        ", displacement_m" if task.step_displacements else "")
    con.execute(f"insert into {task.predictions_table} ({columns}) " + sql.prediction_errors(task))
    score_modes(con, task, "run = $run", {"run": info.run})  # what the metric families read of each mode
    if task.predictions_table == DRIVABLE_PREDICTIONS:  # leaves_drivable, as ade_m / fde_m, on the way in
        score_drivable(con, "run = $run", {"run": info.run})
    record_failures(con, list(rejected))


_STAGED_REJECTED = "_fmae_staged_rejected"
_STAGED_RUN = "_fmae_staged_run"


def _part_tables(part: Path) -> Iterator[pa.Table]:
    """The rows of the staged part `part` in record batches, as tables of PART_SCHEMA; FmaeError for a file
    that is not a part of forecasts (not Parquet, a column missing, a value its type does not hold)."""
    try:
        for batch in pq.ParquetFile(part).iter_batches(columns=list(PREDICTION_COLUMNS)):
            yield pa.Table.from_batches([batch]).select(list(PREDICTION_COLUMNS)).cast(PART_SCHEMA)
    except (pa.ArrowException, OSError, KeyError, ValueError) as exc:
        raise FmaeError(f"{part}: not a part of staged forecasts ({_first_line(exc)}); run the predict again") from None


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _parquet_list(parts: Sequence[Path]) -> str:
    """`parts` as a DuckDB list literal of file names (a view cannot take parameters)."""
    return "[" + ", ".join("'" + str(p).replace("'", "''") + "'" for p in parts) + "]"


def store_staged(
    con: duckdb.DuckDBPyConnection, info: RunInfo, parts: Sequence[Path], rejected: Sequence[IngestFailure] = ()
) -> RunWrite:
    """`store_run` for rows staged on disk (the Parquet files `parts`, `fmae_eval.predict.staging`),
    streamed into DuckDB rather than held in memory: the same checks, the same one transaction.

    The parts are read twice: once in record batches for the checks (by pyarrow: a part that is not
    one, an FmaeError naming it), then by the insert itself (DuckDB's own Parquet reader, the parts'
    schemas unified by name, so a part of wider types made elsewhere is not narrowed to the first part's,
    then cast to the types the checks read them as). A scenario's rows may span several parts: its
    probabilities are summed over all of them.
    """

    columns = list(PREDICTION_COLUMNS)
    found: dict[str, IngestFailure] = {}
    probabilities = []
    for part in parts:
        for table in _part_tables(part):
            for failure in _implausible(table, info, whole=False)[1]:
                found.setdefault(str(failure.scenario_id), failure)
            probabilities.append(table.select(["scenario_id", "mode", "probability"]))
    staged = pa.concat_tables(probabilities) if probabilities else PART_SCHEMA.empty_table().select(
        ["scenario_id", "mode", "probability"])
    for scenario_id, total in _probability_sums(staged).items():
        found.setdefault(scenario_id, IngestFailure(info.checkpoint_path or info.kind, scenario_id,
                                                    failure_stage(info.kind),
                                                    f"the modes' probabilities sum to {total:.6g}, not 1"))
    rejected = (*rejected, *found.values())
    kept = staged.filter(pc.invert(pc.is_in(staged.column("scenario_id"), value_set=pa.array(list(found), pa.string()))))
    num_scenarios = pc.count_distinct(kept.column("scenario_id")).as_py() if kept.num_rows else 0
    if num_scenarios == 0:
        with transaction(con):
            record_failures(con, list(rejected))
        why = ("the input has no forecasts" if not rejected else
               f"all {len(rejected)} scenarios were rejected: {_naming(rejected)}")
        raise EmptyRunError(f"run {info.run}: nothing to write ({why}); an existing run of that name is "
                            "left as it was", rejected)
    num_modes = int(pc.max(kept.column("mode")).as_py()) + 1
    dropped = pa.table({"scenario_id": pa.array(list(found), pa.string())})
    run_name = pa.table({"run": pa.array([info.run], pa.string())})
    with registered(con, **{_STAGED_REJECTED: dropped, _STAGED_RUN: run_name}):
        con.execute(f"""
            create or replace temporary view staged_predictions as
            select r.run, {", ".join(f"cast(s.{c} as {sql_type_name(PART_SCHEMA.field(c).type)}) as {c}" for c in columns)}
            from read_parquet({_parquet_list(parts)}, union_by_name = true) s cross join {_STAGED_RUN} r
            where s.scenario_id not in (select scenario_id from {_STAGED_REJECTED})
        """)
        try:
            with transaction(con):
                _replace_run(con, info, int(num_scenarios), num_modes, rejected)
        finally:
            con.execute("drop view if exists staged_predictions")
    return RunWrite(int(num_scenarios), tuple(rejected))


def write_run(
    con: duckdb.DuckDBPyConnection, info: RunInfo, rows: pa.Table, rejected: Sequence[IngestFailure] = ()
) -> int:
    """`store_run`, returning only the number of scenarios written."""
    return store_run(con, info, rows, rejected).scenarios


def cv_forecasts(con: duckdb.DuckDBPyConnection, scenario_ids: list[str], task: Task) -> pa.Table:
    """The constant-velocity baseline of `task` for `scenario_ids` (its sql/internal/ fragment,
    `task.cv_fragment`, bound to the task's current step and future steps): columns PREDICTION_COLUMNS,
    rows for the task's predictions table, one mode per scenario, probability 1."""
    selected = pa.table({"scenario_id": pa.array(scenario_ids, pa.string())})
    steps = {"current_step": task.current_step, "future_steps": task.future_steps}
    with registered(con, selected_scenarios=selected):
        return con.sql(sql.internal(task.cv_fragment), params=steps).to_arrow_table()


def cv_predictions(con: duckdb.DuckDBPyConnection, scenario_ids: list[str]) -> pa.Table:
    """The constant-velocity baseline's forecasts for `scenario_ids` (sql/internal/cv_forecasts.sql).

    Columns PREDICTION_COLUMNS; one mode per scenario: the focal track's current position moved
    on at its current velocity, probability 1.
    """
    return cv_forecasts(con, scenario_ids, TASKS[SINGLE_AGENT])


def joint_cv_predictions(con: duckdb.DuckDBPyConnection, scenario_ids: list[str]) -> pa.Table:
    """The multi-agent constant-velocity baseline for `scenario_ids` (sql/internal/scored_cv_forecasts.sql).

    Columns PREDICTION_COLUMNS, rows for joint_predictions: one joint mode per scenario, every
    scored track (category 2 or 3) at its current step moved on at its current velocity, probability 1.
    """
    return cv_forecasts(con, scenario_ids, TASKS[MULTI_AGENT])
