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
same checks and results.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import polars as pl

from fmae_eval.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import DEFAULT_CITY_GROUPS, SLICES, check_runs, compute_metrics
from fmae_eval.selection import ScenarioSelection, select_scenario_ids

if TYPE_CHECKING:
    from rich.console import Console

    from fmae_eval.ingest.run import IngestSummary
    from fmae_eval.predict.store import RunWrite
    from trainers.config import TrainConfig
    from trainers.run import RunResult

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
                city_groups: dict[str, Sequence[str]] | None = None) -> pl.DataFrame:
        """The leaderboard metrics of `runs` (what `fmae metrics` prints), overall or by a slice.

        `by`: one of overall, city, city_group, object_type, trajectory_type, difficulty.
        `city_groups`: name -> cities for by="city_group" (default: the paper's two groups).
        """
        names = [runs] if isinstance(runs, str) else list(runs)
        groups = DEFAULT_CITY_GROUPS if city_groups is None else tuple(
            (name, tuple(cities)) for name, cities in city_groups.items())
        if by not in SLICES:
            raise FmaeError(f"by={by!r}: choose one of {', '.join(SLICES)}")
        with self.db.reader() as con:
            check_runs(con, names)
            return _polars(compute_metrics(con, names, by, groups))

    def scenario_metrics(self, run: str) -> pl.DataFrame:
        """One row per scored scenario of `run`: minADE1 ... brier_minFDE6 with city, object and trajectory type."""
        with self.db.reader() as con:
            check_runs(con, [run])
            table = con.sql(
                "select m.*, v.city, v.object_type, v.trajectory_type from scenario_metrics m "
                "join scenario_slices v using (scenario_id) where m.run = $run order by m.scenario_id",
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


def ingest(paths: Sequence[str | Path], db: str | Path | Database, *, split: str | None = None, replace: bool = False,
           workers: int = 0, batch_size: int = 256, memory_limit: str | None = None,
           on_progress: Callable[[int], None] | None = None,
           on_start: Callable[[int], None] | None = None, shard: str | None = None) -> "IngestSummary":
    """`fmae ingest av2`: Argoverse 2 scenario folders (or split folders, or an AV2 root) into `db`.

    `on_start(total)` is called once the scenarios are found, `on_progress(n)` as they land.
    `shard` "I/N": only the scenarios of shard I of N (`fmae_eval.shard`), for `fmae merge` later.
    Returns the summary (ingested, already present, failures with reasons; `.seconds`).
    """
    from fmae_eval.allocator import tune_for_batch_work
    from fmae_eval.ingest.discover import discover_av2
    from fmae_eval.ingest.run import IngestConfig, ingest_av2
    from fmae_eval.shard import parse_shard

    tune_for_batch_work()
    options = {"memory_limit": memory_limit} if memory_limit is not None else {}
    config = IngestConfig(replace=replace, workers=workers, batch_size=batch_size, **options)
    config.check()
    database = db if isinstance(db, Database) else Database(db)
    database.check_file()  # before discovery, which can take long
    chosen = parse_shard(shard) if shard is not None else None
    sources = discover_av2([Path(p) for p in paths], split)
    if chosen is not None:
        sources = [s for s in sources if s.scenario_id in chosen]
    if on_start:
        on_start(len(sources))
    start = time.perf_counter()
    with database.writer() as con:
        summary = ingest_av2(con, sources, config, on_done=on_progress)
    summary.seconds = time.perf_counter() - start
    return summary


def predict(db: str | Path | Database, run: str, *, checkpoint: str | Path | None = None, cv: bool = False,
            split: str | None = None, cities: Sequence[str] = (), where: str | None = None, batch_size: int = 32,
            lock_wait_s: float | None = None, console: "Console | None" = None) -> "RunWrite":
    """`fmae predict`: forecasts of the selected scenarios written as run `run`.

    Returns what was written: `.scenarios` forecast, and `.rejected`, the scenarios left out
    because their forecasts were not finite (also recorded in ingest_errors, stage predict).

    Give a `checkpoint` (fmae's own, the paper's Lightning file, or a bare state dict), or
    `cv=True` for the constant-velocity baseline. An existing run of that name is replaced.
    The database is read in short read-only spans and written once at the end; a lock held by
    another process is waited for up to `lock_wait_s` seconds (default 60) each time.
    Under torchrun every rank calls this; the selection is split over the ranks.
    """
    from rich.console import Console

    from fmae_eval.allocator import tune_for_batch_work
    from fmae_eval.lockwait import LOCK_WAIT_S
    from fmae_eval.predict.staged import SQL_CHUNK, staged_predict
    from fmae_eval.predict.store import RunInfo, cv_predictions

    if cv == (checkpoint is not None):
        raise FmaeError("give a checkpoint, or cv=True (--model cv) for the constant-velocity baseline, not both")
    tune_for_batch_work()
    database = db if isinstance(db, Database) else Database(db)
    wait_s = LOCK_WAIT_S if lock_wait_s is None else lock_wait_s
    ids = select_scenario_ids(database, ScenarioSelection(split=split, cities=tuple(cities), where=where))
    console = console or Console(stderr=True)
    if cv:
        return staged_predict(database, RunInfo(run=run, kind="cv"), ids, lambda con, chunk, _: cv_predictions(con, chunk),
                              lambda rows: rows, console, wait_s, chunk_size=SQL_CHUNK)
    from fmae_eval.predict.model_runner import predict_checkpoint

    return predict_checkpoint(database, Path(checkpoint), run, ids, batch_size, console, wait_s)


def train(config: "TrainConfig", *, resume: bool = False, console: "Console | None" = None) -> "RunResult":
    """`fmae train`: one pre-training, fine-tuning or scratch run (alone or as one process of
    torchrun); returns its result (run folder, best epoch and metric)."""
    from trainers.run import train as run_training

    return run_training(config, resume=resume, console=console)
