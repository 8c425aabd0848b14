"""The pipeline's steps: ingest (every source), predict, ensemble and train, with the checks and
results of the commands of the same names (which call them)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fmae_eval.database.db import Database

if TYPE_CHECKING:
    from rich.console import Console

    from fmae_eval.ensemble import EnsembleResult
    from fmae_eval.ingest.loop import IngestSummary
    from fmae_eval.predict.store import RunWrite
    from trainers.config import TrainConfig
    from trainers.training import RunResult

Progress = Callable[[int], None]


def ingest_source(source: str, paths: Sequence[str | Path], db: str | Path | Database, options: Any = None, *,
                  on_progress: Callable[[int], None] | None = None,
                  on_start: Callable[[Any], None] | None = None) -> "IngestSummary":
    """`fmae ingest SOURCE`: the inputs `paths` of the input format `source` ("av2", "mcap", "ros2",
    "womd"; see fmae_eval/sources/registry.py) into `db`.

    `options`: the format's options (`Av2Options`, `LogOptions` for mcap and ros2, `WomdOptions`; or
    a mapping of their fields by name; None: the defaults). `on_start(total)` is called once the inputs are found (scenarios for av2; the logs'
    frame count for mcap and ros2, None when a log cannot say), `on_progress(n)` as they land.
    Returns the summary (ingested, already present, failures with reasons; `.seconds`; for logs
    `.no_focal`: windows without an eligible focal track, and `.inference_only`).
    """
    from fmae_eval.allocator import tune_for_batch_work
    from fmae_eval.ingest.loop import engine_joined, run_ingest
    from fmae_eval.sources.registry import source_named

    reader = source_named(source)
    # a mapping gives the format's options by name (the command of a format without a function here)
    options = reader.options(**(options or {})) if options is None or isinstance(options, Mapping) else options
    tune_for_batch_work()
    config = reader.config(options)
    config.check()
    reader.check(options)
    database = db if isinstance(db, Database) else Database(db)
    database.check_file()  # before discovery, which can take long
    found = reader.discover([Path(p) for p in paths], options)
    if on_start:
        on_start(reader.count(found))
    # Ray joined (or refused in one line) before the database is opened: a wrong --ray-address leaves no file
    with engine_joined(config):
        start = time.perf_counter()
        with database.writer() as con:
            summary = run_ingest(con, config, lambda: reader.read_chunks(con, found, config), on_progress)
        summary.seconds = time.perf_counter() - start
    summary.notes[:0] = reader.notes(found)
    return summary


def ingest(paths: Sequence[str | Path], db: str | Path | Database, *, split: str | None = None, replace: bool = False,
           workers: int = 0, batch_size: int = 256, memory_limit: str | None = None,
           on_progress: Callable[[int], None] | None = None,
           on_start: Callable[[int], None] | None = None, shard: str | None = None, engine: str = "local",
           ray_address: str | None = None, ray_cpus: int = 0) -> "IngestSummary":
    """`fmae ingest av2`: Argoverse 2 scenario folders (or split folders, or an AV2 root) into `db`.

    `on_start(total)` is called once the scenarios are found, `on_progress(n)` as they land.
    `shard` "I/N": only the scenarios of shard I of N (`fmae_eval.shard`), for `fmae merge` later.
    `engine` "ray": the scenarios are read by Ray tasks (on the cluster at `ray_address`, or a local
    Ray of `ray_cpus` CPUs; docs/cluster.md), written here as a local run writes them.
    Returns the summary (ingested, already present, failures with reasons; `.seconds`).
    """
    from fmae_eval.sources.av2.source import Av2Options

    return ingest_source("av2", paths, db, Av2Options(split=split, replace=replace, workers=workers,
                                                       batch_size=batch_size, memory_limit=memory_limit, shard=shard,
                                                       engine=engine, ray_address=ray_address, ray_cpus=ray_cpus),
                         on_progress=on_progress, on_start=on_start)


def _map_origin(origin: tuple[float, float] | str | None) -> tuple[float, float] | None:
    """A Lanelet2 map's origin (LAT, LON), or its text "LAT,LON" as `--map-origin` takes it (FmaeError if
    malformed or out of range)."""
    from fmae_eval.ingest.lanelet2 import parse_origin

    return parse_origin(origin) if isinstance(origin, str) else origin


def ingest_mcap(paths: Sequence[str | Path], db: str | Path | Database, *, split: str | None = None,
                stride: int | None = None, focal: str = "auto", city: str | None = None,
                objects_topic: str | None = None, map_topic: str | None = None, replace: bool = False,
                batch_size: int = 64, memory_limit: str | None = None,
                on_progress: Callable[[int], None] | None = None,
                on_start: Callable[[int | None], None] | None = None,
                map_path: str | Path | None = None,
                map_origin: tuple[float, float] | str | None = None, engine: str = "local",
                ray_address: str | None = None, ray_cpus: int = 0) -> "IngestSummary":
    """`fmae ingest mcap`: the windows of MCAP logs (files or folders of them) into `db`.

    `focal`: "auto" or a track id; `city` overrides the logs' metadata. `on_start(total)` gets the
    logs' frame count (None when a log has no summary), `on_progress(n)` frames as they are done.
    `map_path`: a Lanelet2 OSM map for logs that carry none (`map_origin`: LAT, LON for a map
    without local coordinates; or its text "LAT,LON"). Returns the summary (`.no_focal`: windows without an eligible
    focal track; `.inference_only`).
    """
    from fmae_eval.ingest.logs.source import LogOptions

    return ingest_source("mcap", paths, db, LogOptions(
        split=split, stride=stride, focal=focal, city=city, objects_topic=objects_topic, map_topic=map_topic,
        map_path=map_path, map_origin=_map_origin(map_origin), replace=replace, batch_size=batch_size, memory_limit=memory_limit,
        engine=engine, ray_address=ray_address, ray_cpus=ray_cpus),
        on_progress=on_progress, on_start=on_start)


def ingest_ros2(paths: Sequence[str | Path], db: str | Path | Database, *, map_path: str | Path,
                map_origin: tuple[float, float] | str | None = None, split: str | None = None, stride: int | None = None,
                focal: str = "auto", city: str | None = None, objects_topic: str | None = None,
                ego_topic: str | None = None, map_frame: str = "map", replace: bool = False, batch_size: int = 64,
                memory_limit: str | None = None, on_progress: Callable[[int], None] | None = None,
                on_start: Callable[[int | None], None] | None = None, engine: str = "local",
                ray_address: str | None = None, ray_cpus: int = 0) -> "IngestSummary":
    """`fmae ingest ros2`: the windows of ROS 2 bags (Autoware TrackedObjects and the ego's Odometry)
    with a Lanelet2 map, into `db`, exactly as `ingest_mcap` cuts logs (source 'ros2').

    `paths`: `.mcap` / `.db3` files, rosbag2 folders or folders of them. `city` defaults to the
    map file's stem. Topics default to Autoware's. `map_origin` as `ingest_mcap` takes it.
    `engine` "ray": each bag read by a Ray task, as `ingest_mcap` does (`ray_address`, `ray_cpus`).
    """
    from fmae_eval.ingest.logs.source import LogOptions

    return ingest_source("ros2", paths, db, LogOptions(
        split=split, stride=stride, focal=focal, city=city, objects_topic=objects_topic, ego_topic=ego_topic,
        map_path=map_path, map_origin=_map_origin(map_origin), map_frame=map_frame, replace=replace, batch_size=batch_size,
        memory_limit=memory_limit, engine=engine, ray_address=ray_address, ray_cpus=ray_cpus),
        on_progress=on_progress, on_start=on_start)


def predict(db: str | Path | Database, run: str, *, checkpoint: str | Path | None = None, cv: bool = False,
            split: str | None = None, cities: Sequence[str] = (), where: str | None = None, batch_size: int = 32,
            lock_wait_s: float | None = None, console: "Console | None" = None,
            task: str | None = None, device: str | None = "cpu", bf16: bool = False, engine: str = "local",
            ray_address: str | None = None, ray_cpus: int = 0, num_actors: int = 0,
            num_gpus_per_actor: float = 0.0) -> "RunWrite":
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
    A checkpoint's model runs on `device` ("cpu", the default; "cuda", "cuda:N"; None: the GPU if any,
    else the CPU), under bfloat16 autocast with `bf16`; a device this machine lacks is a one-line
    FmaeError before anything is read. The constant-velocity baseline ignores both.
    `engine` "ray" (docs/cluster.md): the forecasts are made by `num_actors` Ray actors (0: one per
    cluster CPU), each holding the model once, on `num_gpus_per_actor` of a GPU each (0: on CPUs; the
    actors' device, instead of `device`), on the cluster at `ray_address` or a local Ray of `ray_cpus`
    CPUs; the features are read and the run written here, as with "local".
    """
    from fmae_eval.predict.runs import predict_run

    return predict_run(db, run, checkpoint=checkpoint, cv=cv, split=split, cities=cities, where=where,
                       batch_size=batch_size, lock_wait_s=lock_wait_s, console=console, task=task, device=device,
                       bf16=bf16, engine=engine, ray_address=ray_address, ray_cpus=ray_cpus, num_actors=num_actors,
                       num_gpus_per_actor=num_gpus_per_actor)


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
