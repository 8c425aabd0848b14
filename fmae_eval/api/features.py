"""The model inputs' cache: `build_features` computes and caches them, `feature_status` counts its
state and `feature_version` names the extractor version it holds; what `fmae features build|status` run."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from fmae_eval.database.db import Database
from fmae_eval.tasks import SINGLE_AGENT

if TYPE_CHECKING:
    from fmae_eval.features.cache import FeatureBuildSummary, FeatureStatus


def _database(db: str | Path | Database) -> Database:
    return (db if isinstance(db, Database) else Database(db)).require()


def build_features(db: str | Path | Database, *, split: str | None = None, rebuild: bool = False,
                   batch_size: int = 256, task: str = SINGLE_AGENT, on_start: Callable[[int], None] | None = None,
                   on_progress: Callable[[int], None] | None = None, engine: str = "local",
                   ray_address: str | None = None, ray_cpus: int = 0) -> "FeatureBuildSummary":
    """`fmae features build`: the features of `task` ("single-agent" or "multi-agent") of every scenario of
    `split` (all when None) of `db` computed and cached, `batch_size` scenarios per write transaction.

    Scenarios whose features are current are skipped unless `rebuild`; one that cannot be featurised is
    recorded in feature_errors and in the summary, and never stops the build. `on_start(total)` is told
    how many scenarios the split has once they are counted, `on_progress(n)` as n more are done.
    Raises FmaeError for a database that cannot be opened or a split without scenarios, and
    FeatureBuildStopped (a `fmae_eval.stopping.WorkStopped`) when Ctrl-C or SIGTERM stops it between
    two batches (those written are kept). `engine` "ray" (docs/cluster.md): each batch read here, its
    features computed by a Ray task (on the cluster at `ray_address`, or a local Ray of `ray_cpus` CPUs)
    and written here, the same rows as "local"."""
    from fmae_eval.allocator import tune_for_batch_work
    from fmae_eval.features.cache import FeatureBuildConfig, split_scenario_ids
    from fmae_eval.features.cache import build_features as build
    from fmae_eval.ingest.engine import Engine

    where = Engine(engine, ray_address, ray_cpus)
    where.check()
    tune_for_batch_work()  # batch work, as ingest's and predict's: its numpy temporaries reuse heap pages
    with where.joined():  # Ray joined (or started) before the database is opened
        con = _database(db).connect(read_only=False)
        try:
            config = FeatureBuildConfig(split=split, rebuild=rebuild, batch_size=batch_size, task=task, engine=where)
            total = len(split_scenario_ids(con, split))
            if on_start is not None:
                on_start(total)
            return build(con, None, on_progress, config)
        finally:
            con.close()


def feature_status(db: str | Path | Database, *, split: str | None = None, task: str = SINGLE_AGENT) -> "FeatureStatus":
    """`fmae features status`: how many scenarios of `split` (all when None) have current, stale, missing
    or failed features of `task` in `db` (read-only)."""
    from fmae_eval.features.cache import feature_status as status

    con = _database(db).connect(read_only=True)
    try:
        return status(con, split, task)
    finally:
        con.close()


def feature_version(task: str = SINGLE_AGENT) -> int:
    """The current extractor version of `task`'s features: the version `build_features` writes and
    `feature_status` counts as current."""
    from fmae_eval.features.constants import feature_task

    return feature_task(task).version
