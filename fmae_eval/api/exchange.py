"""What leaves fmae and what comes back in: `export_mcap` (scenarios and forecasts as one MCAP log
for Foxglove), `export_submission` (a run as an Argoverse 2 challenge file), `import_submission` (such
a file as a run), `import_ros2_predictions` (the forecasts an Autoware stack recorded) and
`import_parts` (a run staged by `fmae predict` and kept when the database stayed locked); what
`fmae export mcap|submission` and `fmae import submission|ros2-predictions|parts` run."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fmae_eval.database.db import Database
from fmae_eval.defaults import ROS2_PREDICTIONS_TOPIC
from fmae_eval.tasks import SINGLE_AGENT

if TYPE_CHECKING:
    import duckdb
    import pyarrow as pa

    from fmae_eval.exports.mcap import ExportSummary
    from fmae_eval.failures import IngestFailure
    from fmae_eval.predict.store import RunInfo, RunWrite

Refused = Callable[[Sequence["IngestFailure"]], None]


@dataclass(frozen=True)
class ImportedRun:
    """A run imported from files made elsewhere: its name, the scenarios written, those left out and why
    (the input's, then those the run store refused; also in ingest_errors), the windows the inputs have in the database (ROS 2 bags;
    0 for a submission) and the input files read."""

    run: str
    written: int
    rejected: tuple["IngestFailure", ...]
    windows: int
    inputs: tuple[Path, ...]


def import_parts(folder: str | Path, db: str | Path | Database) -> tuple["RunInfo", "RunWrite"]:
    """The run staged in `folder` (run.json and part-*.parquet) written into `db` in one transaction,
    with predict's checks; the folder is removed when fmae kept it on purpose. Returns the run's
    RunInfo and what was written (scenarios with non-finite forecasts left out, as in predict).

    Raises FmaeError for a folder without run.json (incomplete) or a database that cannot be written."""
    from fmae_eval.predict.staging import KEPT_FILE, read_complete
    from fmae_eval.predict.store import store_staged

    folder = Path(folder)
    info, rejected, parts = read_complete(folder)
    database = db if isinstance(db, Database) else Database(db)
    with database.require().writer() as con:
        written = store_staged(con, info, parts, rejected)
    if (folder / KEPT_FILE).exists():
        shutil.rmtree(folder, ignore_errors=True)
    return info, written


def export_mcap(db: str | Path | Database, out: str | Path, *, scenario_ids: Sequence[str] = (),
                split: str | None = None, city: str | None = None, runs: Sequence[str] = (),
                log_id: str | None = None, scene: bool = True, objects_topic: str | None = None,
                map_topic: str | None = None, on_start: Callable[[int], None] | None = None,
                on_progress: Callable[[int], None] | None = None, force: bool = False,
                source_timeline: bool = False, source_log: str | None = None,
                layout: bool = False) -> "ExportSummary":
    """The scenarios `scenario_ids` (or every scenario of `split`, of one `city`) of `db` as one MCAP
    log in the fmae profile at `out`, with the forecasts of `runs` drawn for Foxglove (a joint run's
    worlds across its actors).

    `source_timeline`: instead, a side-car MCAP on the timeline of the drive log the windows were cut
    from (fmae_eval/exports/source_timeline.py), of the windows of one log (`source_log`: that log,
    as ingest named it or its file name; alone, every window of it). `layout`: also write the Foxglove
    layout for these runs beside `out` (its stem + ".layout.json"; `summary.layout`).

    `on_start(n)` is told how many scenarios will be written once they are chosen, `on_progress(k)`
    as each k are. The file is written beside `out` and renamed into place when complete.
    Raises FmaeError for scenarios of several cities, unknown runs, an `out` that is the database,
    or one that is another DuckDB database unless `force`; with `source_timeline`, for scenarios not
    cut from a drive log, windows whose log times the database lacks, or windows of several logs."""
    from fmae_eval.exports.layout import layout_path, write_layout
    from fmae_eval.exports.mcap import ExportConfig, plan_export, write_export
    from fmae_eval.exports.source_timeline import plan_sidecar, write_sidecar
    from fmae_eval.sources.mcap.profile import MAP_TOPIC, OBJECTS_TOPIC

    database = db if isinstance(db, Database) else Database(db)
    config = ExportConfig(db=database, out=Path(out), scenario_ids=tuple(scenario_ids), split=split, city=city,
                          runs=tuple(runs), log_id=log_id, scene=scene, objects_topic=objects_topic or OBJECTS_TOPIC,
                          map_topic=map_topic or MAP_TOPIC, force=force, source_timeline=source_timeline,
                          source_log=source_log)
    if source_timeline:
        sidecar = plan_sidecar(config)
        if on_start is not None:
            on_start(len(sidecar.windows))
        summary = write_sidecar(sidecar, on_progress=on_progress)
        tasks = sidecar.tasks
    else:
        plan = plan_export(config)
        if on_start is not None:
            on_start(len(plan.placements))
        summary = write_export(plan, on_progress=on_progress)
        tasks = plan.tasks
    if layout:
        summary.layout = write_layout(layout_path(config.out), config.runs, tasks)
    return summary


def _store_imported(con: "duckdb.DuckDBPyConnection", info: "RunInfo", rows: "pa.Table", rejected: Sequence["IngestFailure"],
                    on_refused: Refused | None) -> "RunWrite":
    """`store_run` of the imported rows, whose `.rejected` are the input's `rejected` and then the scenarios
    the run store left out itself (implausible forecasts); with nothing valid to write, `on_refused` of
    all of them and then EmptyRunError."""
    from fmae_eval.predict.store import EmptyRunError, store_run

    try:
        return store_run(con, info, rows, rejected)
    except EmptyRunError as exc:
        if on_refused is not None:
            on_refused(exc.rejected)
        raise


def import_submission(file: str | Path, db: str | Path | Database, run: str, *, task: str = SINGLE_AGENT,
                      on_refused: Refused | None = None) -> ImportedRun:
    """`fmae import submission`: a challenge submission `file` of `task`'s layout (an Argoverse 2
    ChallengeSubmission parquet; for the WOMD task a MotionChallengeSubmission proto) written into `db`
    as run `run` (kind 'submission'), replacing a run of that name, in one transaction.

    Scenarios with unknown ids, a wrong track, wrong shapes or probabilities that do not sum to 1 are left
    out, recorded in ingest_errors (stage import_submission) and returned in `rejected`, with the
    scenarios the run store refuses itself (implausible forecasts). With no valid
    scenario at all the existing run is kept: `on_refused(rejected)` is called, then EmptyRunError (an
    FmaeError, exit code 1) is raised."""
    from fmae_eval.exports.submission import read_submission
    from fmae_eval.failures import IngestFailure
    from fmae_eval.predict.store import RunInfo, file_sha256

    file = Path(file)
    database = db if isinstance(db, Database) else Database(db)
    with database.require().writer() as con:
        rows, problems = read_submission(con, file, task)
        rejected = [IngestFailure(str(file.resolve()), p.scenario_id, "import_submission", p.reason)
                    for p in problems]
        stored = _store_imported(con, RunInfo(run=run, kind="submission", checkpoint_path=str(file.resolve()),
                                              checkpoint_sha256=file_sha256(file), task=task),
                                 rows, rejected, on_refused)
    return ImportedRun(run, stored.scenarios, tuple(stored.rejected), 0, (file,))


def import_ros2_predictions(bags: Sequence[str | Path], db: str | Path | Database, run: str, *,
                            topic: str = ROS2_PREDICTIONS_TOPIC, map_frame: str = "map",
                            on_refused: Refused | None = None) -> ImportedRun:
    """`fmae import ros2-predictions`: the forecasts an Autoware stack recorded (PredictedObjects on `topic`)
    in the ROS 2 `bags` the windows of `db` were ingested from, written as run `run` (kind 'ros2').

    Each window takes the message nearest its current step (within 30 ms) and the focal track's 6 most
    confident paths, resampled to the 60 future steps; messages must be in the frame `map_frame` (one in
    another stops the bag there). Windows without them, or whose paths have a negative or non-finite
    confidence or all confidence 0, are left out, recorded in ingest_errors (stage
    import_ros2_predictions) and returned in `rejected` (with those the run store refuses); with none left,
    `on_refused(rejected)` is called, then EmptyRunError (exit code 1) is raised and the existing run is
    kept. Raises FmaeError for a bag that is missing or has no window in the database."""
    from fmae_eval.exports.ros2_predictions import read_predictions
    from fmae_eval.predict.store import RunInfo
    from fmae_eval.sources.ros2.bags import discover_bags

    found = discover_bags([Path(b) for b in bags])
    database = db if isinstance(db, Database) else Database(db)
    with database.require().writer() as con:
        imported = read_predictions(con, found, topic, map_frame)
        stored = _store_imported(con, RunInfo(run=run, kind="ros2", checkpoint_path=", ".join(map(str, found))),
                                 imported.rows, imported.rejected, on_refused)
    return ImportedRun(run, stored.scenarios, tuple(stored.rejected), imported.windows, tuple(found))


def export_submission(db: str | Path | Database, run: str, out: str | Path, *, task: str = SINGLE_AGENT,
                      force: bool = False) -> int:
    """`fmae export submission`: run `run` of `db` written to the file `out` as a challenge submission of
    `task` (av2's ChallengeSubmission parquet, which its from_parquet reads; WOMD's MotionChallengeSubmission
    proto for the WOMD task), atomically; returns
    the scenarios written. Raises FmaeError for an unknown run, a run of another task, or an `out` that
    is the database, or another DuckDB database unless `force`."""
    from fmae_eval.exports.submission import write_submission

    out = Path(out)
    database = db if isinstance(db, Database) else Database(db)
    database.refuse_as_output(out, force=force)
    with database.reader() as con:
        return write_submission(con, run, out, task, force=force)
