"""`fmae.open(path)`: a `Workspace` over one fmae database, its reads as polars DataFrames and the
pipeline's steps as methods (see the package docstring)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fmae_eval.api.scores import metrics
from fmae_eval.api.steps import ensemble, ingest, predict, train
from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection, select_scenario_ids
from fmae_eval.defaults import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import check_runs, comparison_scenarios
from fmae_eval.tasks import SINGLE_AGENT, TASKS

if TYPE_CHECKING:
    import polars as pl

    from fmae_eval.ensemble import EnsembleResult
    from fmae_eval.ingest.loop import IngestSummary
    from fmae_eval.predict.store import RunWrite
    from trainers.config import TrainConfig
    from trainers.training import RunResult


def _polars(table: Any) -> pl.DataFrame:
    import polars as pl  # lazy: only the workspace's reads need it, not every command that imports the API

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

    def runs(self, task: str | None = None) -> pl.DataFrame:
        """One row per prediction run (kind, checkpoint, size, when it was made), every column of the
        runs table, oldest first; `task`: only that task's runs. `fmae_eval.api.runs(db)` is the
        shorter listing `fmae runs` prints."""
        return self.sql("select * from runs where $task is null or task = $task order by created_at, run", task=task)

    def scenarios(self, split: str | None = None, cities: Sequence[str] = (), where: str | None = None) -> pl.DataFrame:
        """The scenarios table, narrowed like the commands' --split, --cities and --where."""
        selection = ScenarioSelection(split=split, cities=tuple(cities), where=where)
        ids = select_scenario_ids(self.db, selection)
        return self.sql("select * from scenarios where list_contains($ids, scenario_id) order by scenario_id", ids=ids)

    def metrics(self, runs: str | Sequence[str], by: str = "overall",
                city_groups: dict[str, Sequence[str]] | None = None, task: str = SINGLE_AGENT, *,
                split: str | None = None, cities: Sequence[str] = (), where: str | None = None,
                common: bool = True, baseline: str | None = None, resamples: int = BOOTSTRAP_RESAMPLES,
                seed: int = BOOTSTRAP_SEED, families: Sequence[str] | None = None, k: Sequence[int] | None = None,
                horizons: Sequence[float] | None = None, miss_threshold: float | None = None) -> pl.DataFrame:
        """The leaderboard metrics of `runs` (what `fmae metrics` prints), overall or by a slice, with
        their bootstrap intervals (`<metric>_lo`, `<metric>_hi`) and, with several runs, the paired
        differences to `baseline` (default: the first run: `paired`, `<metric>_diff`, `_diff_lo`, `_diff_hi`).

        `by`: one of overall, city, city_group, object_type, trajectory_type, difficulty, source (av2 / mcap),
        or two of them comma-separated ("source,city": a column each).
        `city_groups`: name -> cities for by="city_group" (default: the paper's two groups).
        `task`: "single-agent" (minADE6 ...) or "multi-agent" (AvgMinADE6, AvgMinFDE6, ActorMR6,
        AvgBrierMinFDE6 and the actors counted); every run must be of that task.
        `split`, `cities`, `where`: only those scenarios, as `scenarios` takes them. Several runs are scored
        on the scenarios they all scored, and stderr says how many each has and how many were left out
        (`fmae metrics`' note); `common=False` scores each on all of its own (the rows are then not comparable).
        `resamples`: bootstrap resamples per interval (0: no intervals), `seed` the bootstrap's seed
        (README "Confidence intervals"). `families`, `k`, `horizons`, `miss_threshold`: the metrics beyond the
        leaderboard, as `fmae metrics --metrics/--k/--horizons/--miss-threshold` (`fmae_eval.api.metrics`).
        """
        names = [runs] if isinstance(runs, str) else list(runs)
        groups = None if city_groups is None else list(city_groups.items())
        scores = metrics(self.db, names, by=by, city_groups=groups, task=task, split=split, cities=cities,
                         where=where, common=common, baseline=baseline, resamples=resamples, seed=seed,
                         families=families, k=k, horizons=horizons, miss_threshold=miss_threshold)
        for line in scores.scenarios.notes():
            print(line, file=sys.stderr)
        return _polars(scores.table)

    def scenario_metrics(self, run: str, task: str = SINGLE_AGENT, *, split: str | None = None,
                         cities: Sequence[str] = (), where: str | None = None) -> pl.DataFrame:
        """One row per scored scenario of `run`: minADE1 ... brier_minFDE6 with city, object and trajectory type.

        `task="multi-agent"`: the joint_scenario_metrics view's rows (num_tracks, best_mode,
        AvgMinADE6, AvgMinFDE6, missed_actors, AvgBrierMinFDE6) with the same slice columns.
        `split`, `cities`, `where`: only those scenarios, as `scenarios` takes them."""
        with self.db.reader() as con:
            check_runs(con, [run], task)
            ids, _ = comparison_scenarios(con, [run], task, ScenarioSelection(split=split or None,
                                          cities=tuple(cities), where=where or None), database=str(self.db))
            view = TASKS[task].scenario_metrics
            table = con.sql(
                f"select m.*, s.city, v.object_type, v.trajectory_type from {view} m "
                "join scenarios s using (scenario_id) left join scenario_slices v using (scenario_id) "
                "where m.run = $run and ($ids is null or m.scenario_id in (select unnest($ids))) "
                "order by m.scenario_id",
                params={"run": run, "ids": ids},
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
