"""The Python API: what notebooks use, and what the CLI commands call.

    import fmae_eval as fmae

    ws = fmae.open("out/demo/fmae.duckdb")
    ws.metrics(["cv", "model"], by="city")      # polars DataFrame, one row per run and city
    ws.scenario_metrics("model").sort("minFDE6", descending=True).head()
    ws.predictions("model", scenario_id)        # the modes of one forecast
    ws.scenarios(split="val", cities=["austin"])
    ws.sql("select city, count(*) from scenarios group by city")

Every read opens the file read-only for that call and closes it again, so a notebook never
holds DuckDB's lock between cells: `fmae ingest` or `fmae predict` can write meanwhile.
Results come back as polars DataFrames through DuckDB's Arrow hand-off (no Python rows).

The pipeline's steps are methods too (`ws.ingest(paths)`, `ws.predict(run, cv=True)`,
`ws.train(config)`; `fmae.open(path, create=True)` for a new file), and module functions
here (`ingest`, `predict`, `train`), which the commands of the same names call, with the
same checks and results; `ingest_source(source, paths, db, options)` ingests any input format
(av2, mcap, ros2), and `ingest`, `ingest_mcap`, `ingest_ros2` are it with keyword options.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import polars as pl

from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection, select_scenario_ids
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import DEFAULT_CITY_GROUPS, SLICES, check_runs, compute_metrics
from fmae_eval.tasks import SINGLE_AGENT, TASKS

if TYPE_CHECKING:
    from rich.console import Console

    from fmae_eval.ensemble import EnsembleResult
    from fmae_eval.ingest.loop import IngestSummary
    from fmae_eval.predict.store import RunWrite
    from trainers.config import TrainConfig
    from trainers.training import RunResult

Progress = Callable[[int], None]


def _polars(table: Any) -> pl.DataFrame:
    frame = pl.from_arrow(table)
    assert isinstance(frame, pl.DataFrame)
    return frame


@dataclass(frozen=True)
class Workspace:
    """One fmae database: reads as polars DataFrames, and the pipeline's steps; see the module docstring."""

    db: Database

    def ingest(self, paths: Sequence[str | Path], **options: Any) -> "IngestSummary":
        """`fmae ingest av2` into this database; options as `ingest`."""
        return ingest(paths, self.db, **options)

    def predict(self, run: str, **options: Any) -> "RunWrite":
        """`fmae predict` over this database; options as `predict`."""
        return predict(self.db, run, **options)

    def ensemble(self, runs: Sequence[str], out_run: str, **options: Any) -> "EnsembleResult":
        """`fmae ensemble` of `runs` into run `out_run`; options as `ensemble`."""
        return ensemble(self.db, runs, out_run, **options)

    def train(self, config: "TrainConfig", **options: Any) -> "RunResult":
        """`fmae train` with `config` (its database must be this one)."""
        if Path(config.db.path).resolve() != self.db.path.resolve():
            raise FmaeError(f"the training config reads {config.db}, this workspace is {self.db}")
        return train(config, **options)

    def sql(self, query: str, **params: Any) -> pl.DataFrame:
        """Any read-only SQL over the database's tables and views, `$name` bound from `params`."""
        with self.db.reader() as con:
            return _polars(con.sql(query, params=params or None).to_arrow_table())

    def runs(self) -> pl.DataFrame:
        """One row per prediction run (kind, checkpoint, size, when it was made)."""
        return self.sql("select * from runs order by created_at, run")

    def scenarios(self, split: str | None = None, cities: Sequence[str] = (), where: str | None = None) -> pl.DataFrame:
        """The scenarios table, narrowed like the commands' --split, --cities and --where."""
        selection = ScenarioSelection(split=split, cities=tuple(cities), where=where)
        ids = select_scenario_ids(self.db, selection)
        return self.sql("select * from scenarios where list_contains($ids, scenario_id) order by scenario_id", ids=ids)

    def metrics(self, runs: str | Sequence[str], by: str = "overall",
                city_groups: dict[str, Sequence[str]] | None = None, task: str = SINGLE_AGENT) -> pl.DataFrame:
        """The leaderboard metrics of `runs` (what `fmae metrics` prints), overall or by a slice.

        `by`: one of overall, city, city_group, object_type, trajectory_type, difficulty, source (av2 / mcap).
        `city_groups`: name -> cities for by="city_group" (default: the paper's two groups).
        `task`: "single-agent" (minADE6 ...) or "multi-agent" (AvgMinADE6, AvgMinFDE6, ActorMR6,
        AvgBrierMinFDE6 and the actors counted); every run must be of that task.
        """
        names = [runs] if isinstance(runs, str) else list(runs)
        groups = DEFAULT_CITY_GROUPS if city_groups is None else tuple(
            (name, tuple(cities)) for name, cities in city_groups.items())
        if by not in SLICES:
            raise FmaeError(f"by={by!r}: choose one of {', '.join(SLICES)}")
        with self.db.reader() as con:
            check_runs(con, names, task)
            return _polars(compute_metrics(con, names, by, groups, task))

    def scenario_metrics(self, run: str, task: str = SINGLE_AGENT) -> pl.DataFrame:
        """One row per scored scenario of `run`: minADE1 ... brier_minFDE6 with city, object and trajectory type.

        `task="multi-agent"`: the joint_scenario_metrics view's rows (num_tracks, best_mode,
        AvgMinADE6, AvgMinFDE6, missed_actors, AvgBrierMinFDE6) with the same slice columns."""
        with self.db.reader() as con:
            check_runs(con, [run], task)
            view = TASKS[task].scenario_metrics
            table = con.sql(
                f"select m.*, s.city, v.object_type, v.trajectory_type from {view} m "
                "join scenarios s using (scenario_id) left join scenario_slices v using (scenario_id) "
                "where m.run = $run order by m.scenario_id",
                params={"run": run},
            ).to_arrow_table()
        return _polars(table)

    def predictions(self, run: str, scenario_id: str) -> pl.DataFrame:
        """The forecast modes of `run` for one scenario: mode, probability, x and y (world frame), errors."""
        with self.db.reader() as con:
            check_runs(con, [run])
            table = con.sql(
                "select scenario_id, track_id, mode, probability, x, y, ade_m, fde_m from predictions "
                "where run = $run and scenario_id = $scenario order by mode",
                params={"run": run, "scenario": scenario_id},
            ).to_arrow_table()
        if table.num_rows == 0:
            raise FmaeError(f"run {run} has no forecast for scenario {scenario_id}")
        return _polars(table)


def open(path: str | Path, create: bool = False) -> Workspace:  # noqa: A001 - the notebook's verb: fmae.open(...)
    """The workspace of an existing fmae database (or of a new file with ``create=True``)."""
    database = Database(path)
    if create:
        database.check_file()
    else:
        database.require()
    return Workspace(database)


def ingest_source(source: str, paths: Sequence[str | Path], db: str | Path | Database, options: Any = None, *,
                  on_progress: Callable[[int], None] | None = None,
                  on_start: Callable[[Any], None] | None = None) -> "IngestSummary":
    """`fmae ingest SOURCE`: the inputs `paths` of the input format `source` ("av2", "mcap", "ros2"; see
    fmae_eval/sources/registry.py) into `db`.

    `options`: the format's options (`Av2Options`, or `LogOptions` for mcap and ros2; None: the
    defaults). `on_start(total)` is called once the inputs are found (scenarios for av2; the logs'
    frame count for mcap and ros2, None when a log cannot say), `on_progress(n)` as they land.
    Returns the summary (ingested, already present, failures with reasons; `.seconds`; for logs
    `.no_focal`: windows without an eligible focal track, and `.inference_only`).
    """
    from fmae_eval.allocator import tune_for_batch_work
    from fmae_eval.ingest.loop import run_ingest
    from fmae_eval.sources.registry import source_named

    reader = source_named(source)
    options = reader.options() if options is None else options
    tune_for_batch_work()
    config = reader.config(options)
    config.check()
    reader.check(options)
    database = db if isinstance(db, Database) else Database(db)
    database.check_file()  # before discovery, which can take long
    found = reader.discover([Path(p) for p in paths], options)
    if on_start:
        on_start(reader.count(found))
    start = time.perf_counter()
    with database.writer() as con:
        summary = run_ingest(con, config, lambda: reader.read_chunks(con, found, config), on_progress)
    summary.notes[:0] = reader.notes(found)
    summary.seconds = time.perf_counter() - start
    return summary


def ingest(paths: Sequence[str | Path], db: str | Path | Database, *, split: str | None = None, replace: bool = False,
           workers: int = 0, batch_size: int = 256, memory_limit: str | None = None,
           on_progress: Callable[[int], None] | None = None,
           on_start: Callable[[int], None] | None = None, shard: str | None = None) -> "IngestSummary":
    """`fmae ingest av2`: Argoverse 2 scenario folders (or split folders, or an AV2 root) into `db`.

    `on_start(total)` is called once the scenarios are found, `on_progress(n)` as they land.
    `shard` "I/N": only the scenarios of shard I of N (`fmae_eval.shard`), for `fmae merge` later.
    Returns the summary (ingested, already present, failures with reasons; `.seconds`).
    """
    from fmae_eval.sources.av2.source import Av2Options

    return ingest_source("av2", paths, db, Av2Options(split=split, replace=replace, workers=workers,
                                                       batch_size=batch_size, memory_limit=memory_limit, shard=shard),
                         on_progress=on_progress, on_start=on_start)


def ingest_mcap(paths: Sequence[str | Path], db: str | Path | Database, *, split: str | None = None,
                stride: int | None = None, focal: str = "auto", city: str | None = None,
                objects_topic: str | None = None, map_topic: str | None = None, replace: bool = False,
                batch_size: int = 64, memory_limit: str | None = None,
                on_progress: Callable[[int], None] | None = None,
                on_start: Callable[[int | None], None] | None = None,
                map_path: str | Path | None = None, map_origin: tuple[float, float] | None = None) -> "IngestSummary":
    """`fmae ingest mcap`: the windows of MCAP logs (files or folders of them) into `db`.

    `focal`: "auto" or a track id; `city` overrides the logs' metadata. `on_start(total)` gets the
    logs' frame count (None when a log has no summary), `on_progress(n)` frames as they are done.
    `map_path`: a Lanelet2 OSM map for logs that carry none (`map_origin`: LAT, LON for a map
    without local coordinates). Returns the summary (`.no_focal`: windows without an eligible
    focal track; `.inference_only`).
    """
    from fmae_eval.ingest.logs.source import LogOptions

    return ingest_source("mcap", paths, db, LogOptions(
        split=split, stride=stride, focal=focal, city=city, objects_topic=objects_topic, map_topic=map_topic,
        map_path=map_path, map_origin=map_origin, replace=replace, batch_size=batch_size, memory_limit=memory_limit),
        on_progress=on_progress, on_start=on_start)


def ingest_ros2(paths: Sequence[str | Path], db: str | Path | Database, *, map_path: str | Path,
                map_origin: tuple[float, float] | None = None, split: str | None = None, stride: int | None = None,
                focal: str = "auto", city: str | None = None, objects_topic: str | None = None,
                ego_topic: str | None = None, map_frame: str = "map", replace: bool = False, batch_size: int = 64,
                memory_limit: str | None = None, on_progress: Callable[[int], None] | None = None,
                on_start: Callable[[int | None], None] | None = None) -> "IngestSummary":
    """`fmae ingest ros2`: the windows of ROS 2 bags (Autoware TrackedObjects and the ego's Odometry)
    with a Lanelet2 map, into `db`, exactly as `ingest_mcap` cuts logs (source 'ros2').

    `paths`: `.mcap` / `.db3` files, rosbag2 folders or folders of them. `city` defaults to the
    map file's stem. Topics default to Autoware's.
    """
    from fmae_eval.ingest.logs.source import LogOptions

    return ingest_source("ros2", paths, db, LogOptions(
        split=split, stride=stride, focal=focal, city=city, objects_topic=objects_topic, ego_topic=ego_topic,
        map_path=map_path, map_origin=map_origin, map_frame=map_frame, replace=replace, batch_size=batch_size,
        memory_limit=memory_limit), on_progress=on_progress, on_start=on_start)


def predict(db: str | Path | Database, run: str, *, checkpoint: str | Path | None = None, cv: bool = False,
            split: str | None = None, cities: Sequence[str] = (), where: str | None = None, batch_size: int = 32,
            lock_wait_s: float | None = None, console: "Console | None" = None,
            task: str | None = None) -> "RunWrite":
    """`fmae predict`: forecasts of the selected scenarios written as run `run`.

    `task` ("single-agent" or "multi-agent"; None: the checkpoint's, single-agent for cv) must match
    what the checkpoint was trained for; a multi-agent checkpoint writes every scored track's joint
    modes (joint_predictions), and scenarios it cannot featurise are rejected like non-finite ones.

    Returns what was written: `.scenarios` forecast, and `.rejected`, the scenarios left out
    because their forecasts were not finite (also recorded in ingest_errors, stage predict).

    Give a `checkpoint` (fmae's own, the paper's Lightning file, or a bare state dict), or
    `cv=True` for the constant-velocity baseline. An existing run of that name is replaced.
    `task="multi-agent"`: joint forecasts of every scored track (table joint_predictions).
    The database is read in short read-only spans and written once at the end; a lock held by
    another process is waited for up to `lock_wait_s` seconds (default 60) each time.
    Under torchrun every rank calls this; the selection is split over the ranks.
    """
    from rich.console import Console

    from fmae_eval.allocator import tune_for_batch_work
    from fmae_eval.database.lockwait import LOCK_WAIT_S
    from fmae_eval.predict.pipeline import SQL_CHUNK, staged_predict
    from fmae_eval.predict.store import RunInfo, cv_forecasts

    if task is not None and task not in TASKS:
        raise FmaeError(f"task={task!r}: choose one of {', '.join(TASKS)}")
    if cv == (checkpoint is not None):
        raise FmaeError("give a checkpoint, or cv=True (--model cv) for the constant-velocity baseline, not both")
    tune_for_batch_work()
    database = db if isinstance(db, Database) else Database(db)
    wait_s = LOCK_WAIT_S if lock_wait_s is None else lock_wait_s
    ids = select_scenario_ids(database, ScenarioSelection(split=split, cities=tuple(cities), where=where))
    console = console or Console(stderr=True)
    if cv:
        spec = TASKS[task or SINGLE_AGENT]
        return staged_predict(database, RunInfo(run=run, kind="cv", task=spec.name), ids,
                              lambda con, chunk, _: cv_forecasts(con, chunk, spec), lambda rows: rows, console, wait_s,
                              chunk_size=SQL_CHUNK)
    from fmae_eval.predict.model_runner import predict_checkpoint

    return predict_checkpoint(database, Path(checkpoint), run, ids, batch_size, console, wait_s, task=task)


def ensemble(db: str | Path | Database, runs: Sequence[str], out_run: str, *, method: str = "kmeans",
             modes: int = 6, weights: Sequence[float] | None = None, radius_m: float | None = None,
             iterations: int | None = None, intersect: bool = False, replace: bool = False) -> "EnsembleResult":
    """`fmae ensemble`: the forecasts of `runs` merged into run `out_run` (kind 'ensemble').

    `method` "kmeans" (probability-weighted k-means of the endpoints) or "nms"; `weights` one per
    run (default equal); `radius_m` the distance at which endpoints count as one (default 2 m);
    `iterations` of k-means (default 10). Runs that cover different scenarios are refused unless
    `intersect`; an existing `out_run` unless `replace`. Returns the write, the scenarios left out
    and the seconds spent reading, merging and storing.
    """
    from fmae_eval.ensemble import EnsembleConfig
    from fmae_eval.ensemble import ensemble as run_ensemble
    from fmae_eval.ensemble.combine import DEFAULT_ITERATIONS, DEFAULT_RADIUS_M

    config = EnsembleConfig(runs=tuple(runs), out_run=out_run, method=method, modes=modes,
                            weights=None if weights is None or len(weights) == 0 else tuple(float(w) for w in weights),
                            radius_m=DEFAULT_RADIUS_M if radius_m is None else radius_m,
                            iterations=DEFAULT_ITERATIONS if iterations is None else iterations,
                            intersect=intersect, replace=replace)
    database = db if isinstance(db, Database) else Database(db)
    return run_ensemble(database, config)


def train(config: "TrainConfig", *, resume: bool = False, console: "Console | None" = None) -> "RunResult":
    """`fmae train`: one pre-training, fine-tuning or scratch run (alone or as one process of
    torchrun); returns its result (run folder, best epoch and metric)."""
    from trainers.training import train as run_training

    return run_training(config, resume=resume, console=console)
