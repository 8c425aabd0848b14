"""The feature cache: `scenario_features` rows written by `build_features`, one writer at a time.

The multi-agent task's features (``FeatureBuildConfig.task``) live in their own table,
`scenario_features_multiagent`, with their own extractor version; their failures are the
`feature_errors` rows of task 'multi-agent'. Everything below holds for either.

A cached row is *current* when its feature_version equals FEATURE_VERSION and its
source_ingested_at equals the scenario's scenarios.ingested_at; anything else is stale and
rebuilt by the next build. Every batch is one transaction: its scenarios' old rows and errors
are deleted and the new ones inserted together, so a scenario's features land whole or not at
all, and a build stopped half way keeps the batches it committed.
"""

from __future__ import annotations

import contextlib
import datetime as dt
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import duckdb
import pyarrow as pa

from fmae_eval.database.transaction import registered, scoped_settings, transaction
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.features import constants
from fmae_eval.features.extract import extract_batch
from fmae_eval.features.fetch import StorageRanges, storage_ranges
from fmae_eval.features.remote import feature_rows, featurise, raw_batch
from fmae_eval.features.sample import FeatureFailure
from fmae_eval.ingest.engine import Engine, map_in_order
from fmae_eval.stopping import WorkStopped, signals_deferred, stop_on_signals, stopped_by
from fmae_eval.tasks import SINGLE_AGENT

_IDS = "_fmae_feature_build_ids"
_ROWS = "_fmae_feature_rows"
_ERRORS = "_fmae_feature_error_rows"
DEFAULT_BATCH_SIZE = 256

# DuckDB's checkpoint rewrites (and recompresses: ZSTD, for blobs this long) the last row group of a table it
# appended to, whole, and merges small row groups (its vacuum), rewriting every blob of those too. Under the
# default checkpoint_threshold (16 MiB) a build checkpointed about every batch (a batch's blobs are 12 to 25
# MiB), so each batch rewrote more of the blobs written before it and the write slowed as the cache grew
# (docs/cluster.md, "The write of the cache rows"). With a checkpoint per ~10,000 scenarios a blob is written
# to the WAL once and compressed once at the build's few checkpoints; the last, explicit, ends the build.
# The WAL and the rows not yet checkpointed (in DuckDB's buffer pool, spilled when over its memory limit)
# reach that size.
_WRITE_SETTINGS = {"checkpoint_threshold": "1GB"}


@dataclass(frozen=True)
class FeatureBuildConfig:
    """What `fmae features` builds: a split or all, rebuild or not, scenarios per batch, and the task."""
    split: str | None = None  # only scenarios of this split; None: every split
    rebuild: bool = False  # recompute scenarios whose cached features are current too
    batch_size: int = DEFAULT_BATCH_SIZE  # scenarios per SQL fetch and per write transaction
    task: str = SINGLE_AGENT  # a task name (fmae_eval/tasks.py): whose features, in its own table and version
    engine: Engine = Engine()  # where the features are computed (`--engine ray`: Ray tasks); read and written here


class FeatureBuildStopped(WorkStopped):
    """Ctrl-C or SIGTERM stopped the build between two batches; the message says what was kept."""


@dataclass
class FeatureBuildSummary:
    """Scenarios asked for, built, skipped as already current, and the failures."""
    requested: int = 0
    built: int = 0
    skipped_current: int = 0
    failures: list[FeatureFailure] = field(default_factory=list)

    @property
    def failed(self) -> int:
        """How many scenarios failed."""
        return len(self.failures)


def _ids_table(ids: Sequence[str]) -> pa.Table:
    return pa.table({"scenario_id": pa.array(list(ids), pa.string())})



def split_scenario_ids(con: duckdb.DuckDBPyConnection, split: str | None) -> list[str]:
    """Scenario ids of `split` (all when None), sorted; FmaeError naming the splits present if none."""
    if split is None:
        return [r[0] for r in con.execute("select scenario_id from scenarios order by scenario_id").fetchall()]
    ids = [r[0] for r in con.execute(
        "select scenario_id from scenarios where split = ? order by scenario_id", [split]).fetchall()]
    if not ids:
        splits = [r[0] for r in con.execute("select distinct split from scenarios order by 1").fetchall()]
        present = ", ".join(splits) if splits else "none: the database holds no scenarios yet"
        raise FmaeError(f"no scenarios in split {split!r}; splits present: {present}")
    return ids


def current_ids(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str],
                task: str | constants.FeatureTask = SINGLE_AGENT) -> set[str]:
    """The scenarios among `scenario_ids` whose cached features (of `task`) are current."""
    spec = constants.feature_task(task)
    with registered(con, **{_IDS: _ids_table(scenario_ids)}):
        rows = con.execute(
            f"""select f.scenario_id from {_IDS} i
                join {spec.table} f on f.scenario_id = i.scenario_id
                join scenarios s on s.scenario_id = i.scenario_id
                where f.feature_version = ? and f.source_ingested_at = s.ingested_at""",
            [spec.version],
        ).fetchall()
    return {r[0] for r in rows}


def _write_batch(con: duckdb.DuckDBPyConnection, batch_ids: list[str], rows: pa.Table,
                 failures: list[FeatureFailure], spec: constants.FeatureTask) -> None:
    """A batch's cache rows (`feature_rows`) and failures in one transaction, its old ones replaced."""
    now = dt.datetime.now()
    errors = pa.table({
        "scenario_id": pa.array([f.scenario_id for f in failures], pa.string()),
        "error": pa.array([f.error for f in failures], pa.string()),
    })
    columns = ", ".join(rows.column_names)
    try:
        with registered(con, **{_IDS: _ids_table(batch_ids), _ROWS: rows, _ERRORS: errors}), transaction(con):
            con.execute(f"delete from {spec.table} where scenario_id in (select scenario_id from {_IDS})")
            con.execute(f"delete from feature_errors where scenario_id in (select scenario_id from {_IDS}) "
                        "and coalesce(task, ?) = ?", [SINGLE_AGENT, spec.name])
            con.execute(f"insert into {spec.table} ({columns}) select {columns} from {_ROWS}")
            con.execute(
                f"""insert into feature_errors (scenario_id, feature_version, error, source_ingested_at, "at", task)
                    select e.scenario_id, ?, e.error, s.ingested_at, ?, ?
                    from {_ERRORS} e left join scenarios s on s.scenario_id = e.scenario_id""",
                [spec.version, now, spec.name],
            )
    except duckdb.Error as exc:
        raise FmaeError(
            f"writing the features of {len(batch_ids)} scenarios (first {batch_ids[0]}) failed: {first_line(exc)}; "
            "nothing of that batch was written, earlier batches are kept; fix the cause and build again"
        ) from exc


@contextlib.contextmanager
def batch_writer(con: duckdb.DuckDBPyConnection,
                 spec: constants.FeatureTask) -> Iterator[Callable[[list[str], pa.Table, list[FeatureFailure]], None]]:
    """`write(batch_ids, rows, failures)` for each batch of a build in turn, each in one transaction
    (`_write_batch`), under the build's DuckDB settings (_WRITE_SETTINGS: few checkpoints), then one checkpoint.
    The connection's settings are restored however the block is left; a block left by an exception skips the
    checkpoint (what its batches committed is in the WAL, checkpointed by the next commit or close)."""
    with scoped_settings(con, _WRITE_SETTINGS):
        yield lambda batch_ids, rows, failures: _write_batch(con, batch_ids, rows, failures, spec)
    con.execute("checkpoint")


def build_features(
    con: duckdb.DuckDBPyConnection,
    scenario_ids: Sequence[str] | None = None,
    on_progress: Callable[[int], None] | None = None,
    config: FeatureBuildConfig = FeatureBuildConfig(),
) -> FeatureBuildSummary:
    """Computes and caches the features of `scenario_ids` (default: every scenario of config.split).

    Needs a writable connection (the only one on the file: DuckDB allows one writer or many
    read-only processes). Scenarios with current features are skipped unless config.rebuild.
    A scenario that cannot be featurised is recorded in feature_errors and in the summary;
    it never stops the build. on_progress(n) is called as n more scenarios are done.
    """
    if config.batch_size < 1:
        raise FmaeError(f"batch size must be at least 1, got {config.batch_size}")
    spec = constants.feature_task(config.task)
    if scenario_ids is None:
        ids = split_scenario_ids(con, config.split)
    else:
        ids = list(dict.fromkeys(scenario_ids))
        if config.split is not None:
            in_split = set(split_scenario_ids(con, config.split))
            ids = [i for i in ids if i in in_split]
    summary = FeatureBuildSummary(requested=len(ids))
    if not config.rebuild:
        current = current_ids(con, ids, spec)
        ids = [i for i in ids if i not in current]
        summary.skipped_current = len(current)
        if on_progress and current:
            on_progress(len(current))
    ranges = storage_ranges(con) if ids else None
    if ranges is not None:
        ids = ranges.storage_order(ids)  # batches of scenarios stored together read few row groups
    batches = [ids[start : start + config.batch_size] for start in range(0, len(ids), config.batch_size)]
    with stop_on_signals() as stop:
        try:
            with batch_writer(con, spec) as write:
                for batch, (rows, failures) in zip(batches, _extracted(con, batches, ranges, spec, config.engine)):
                    stop.check()  # a stop whose exception was lost in a DuckDB query stops here
                    with signals_deferred():  # Ctrl-C never lands between a commit and its count
                        write(batch, rows, failures)
                        summary.built += rows.num_rows
                        summary.failures.extend(failures)
                        if on_progress:
                            on_progress(len(batch))
        except BaseException as exc:
            stopped = stopped_by(exc, stop)
            if stopped is None:
                raise
            raise FeatureBuildStopped(
                f"{stopped.how}: the features of {summary.built} scenarios built by this run are committed and "
                "kept; run the same command again to build the rest", stopped.exit_code
            ) from None
    return summary


def _extracted(con: duckdb.DuckDBPyConnection, batches: list[list[str]], ranges: StorageRanges | None,
               spec: constants.FeatureTask, engine: Engine) -> Iterator[tuple[pa.Table, list[FeatureFailure]]]:
    """Each batch's cache rows (`feature_rows`) and failures, in order: extracted here, or with `--engine ray`
    its raw rows read here (`raw_batch`, a bounded number ahead) and featurised by Ray tasks (`featurise`: the
    local extractor over those rows), so the rows are the local ones."""
    if not engine.is_ray:
        for batch in batches:
            features, failures = extract_batch(con, batch, ranges, spec)
            yield feature_rows(features, dt.datetime.now(), spec.version), failures
        return
    yield from map_in_order(engine, featurise, (raw_batch(con, batch, ranges, spec) for batch in batches))


@dataclass(frozen=True)
class FeatureStatus:
    """Counts of a task's feature cache: scenarios, current, stale, missing and failed."""
    scenarios: int
    current: int
    stale: int  # built by another extractor version or before the scenario was re-ingested
    missing: int  # never built, and no recorded failure
    failed: int  # not built: the failure is recorded in feature_errors for this version and ingest


def feature_status(con: duckdb.DuckDBPyConnection, split: str | None = None,
                   task: str | constants.FeatureTask = SINGLE_AGENT) -> FeatureStatus:
    """Counts of the cache's state (of `task`'s features) over the scenarios of `split` (all when None)."""
    spec = constants.feature_task(task)
    row = con.execute(
        f"""
        with s as (select scenario_id, ingested_at from scenarios where ? is null or split = ?)
        select count(*),
               count(*) filter (f.feature_version = ? and f.source_ingested_at = s.ingested_at),
               count(*) filter (f.scenario_id is not null
                                and not (f.feature_version = ? and f.source_ingested_at = s.ingested_at)),
               count(*) filter (f.scenario_id is null and e.scenario_id is null),
               count(*) filter (f.scenario_id is null and e.scenario_id is not null)
        from s
        left join {spec.table} f on f.scenario_id = s.scenario_id
        left join (select distinct scenario_id, source_ingested_at from feature_errors
                   where feature_version = ? and coalesce(task, ?) = ?) e
            on e.scenario_id = s.scenario_id and e.source_ingested_at = s.ingested_at
        """,
        [split, split, spec.version, spec.version, spec.version, SINGLE_AGENT, spec.name],
    ).fetchall()[0]
    return FeatureStatus(*(int(v) for v in row))
