"""A batch's features for forecasting: the task's current cache rows decoded, the other scenarios extracted.

`fmae predict --checkpoint` reads each chunk through `cached_or_extracted`. One read of the task's cache
table (`FeatureTask.table`) per chunk gives the chunk's rows that are current by the cache's own definition
(`fmae_eval.features.cache`: feature_version equal to the task's extractor version, source_ingested_at
equal to the scenario's ingested_at), decoded into the `ScenarioFeatures` the extractor gives: the blob
holds the extractor's arrays byte for byte and the row its float64 origin and heading, so a model's
forecasts are the same to the bit. Every other scenario of the chunk (no row, a stale row, a blob that
does not fit its counts) is extracted from the raw tables as without a cache (`extract_batch`), in the same
call, its failures exactly the extractor's. A recorded feature_errors row is not read: the extractor gives
that outcome itself. The features come back in the chunk's order.
"""

from __future__ import annotations

from collections.abc import Sequence

import duckdb
import pyarrow as pa
import pyarrow.compute as pc

from fmae_eval.database.transaction import registered
from fmae_eval.features.constants import FeatureTask, feature_task
from fmae_eval.features.extract import ScenarioFeatures, extract_batch
from fmae_eval.features.fetch import StorageRanges
from fmae_eval.features.sample import FeatureError, FeatureFailure, decode_arrays
from fmae_eval.tasks import SINGLE_AGENT

_IDS = "_fmae_reuse_ids"
_ROWS = "_fmae_reuse_rows"


def _current_sql(spec: FeatureTask) -> str:
    """The chunk's current cache rows without their blobs, with each row's place in the table (its rowid)."""
    return f"""
select f.rowid as cache_row, f.scenario_id, f.city, f.focal_track_id, f.num_agents, f.num_lanes, f.origin_x,
       f.origin_y, f.theta, f.track_ids, f.source_ingested_at
from {spec.table} f
join scenarios s on s.scenario_id = f.scenario_id
where f.scenario_id in (select scenario_id from {_IDS})
  and f.feature_version = $version and f.source_ingested_at = s.ingested_at
"""


def _blobs_sql(spec: FeatureTask) -> str:
    """The blobs of the rows found, the scan limited to their rowid span (a build writes a batch's rows
    together, in the storage order predict reads in: the span is the chunk's, whatever the cache's size)."""
    return f"""
select rowid as cache_row, tensors from {spec.table}
where rowid between $lo and $hi and rowid in (select cache_row from {_ROWS})
"""


def current_features(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str],
                     task: str | FeatureTask = SINGLE_AGENT) -> dict[str, ScenarioFeatures]:
    """The features of those of `scenario_ids` whose cached features (of `task`) are current, decoded from
    the cache, by scenario id: two queries for all of them (the rows, then the blobs of those found, so
    the blob column is read over their span only: a join reading it whole costs the cache's size per call).
    A row whose blob does not fit its agent and lane counts is left out (the caller extracts that
    scenario instead)."""
    spec = feature_task(task)
    ids = pa.table({"scenario_id": pa.array(list(scenario_ids), pa.string())})
    with registered(con, **{_IDS: ids}):
        rows = con.sql(_current_sql(spec), params={"version": spec.version}).to_arrow_table()
    if rows.num_rows == 0:
        return {}
    places = rows.column("cache_row").combine_chunks()
    span = pc.min_max(places)
    with registered(con, **{_ROWS: pa.table({"cache_row": places})}):
        stored = con.sql(_blobs_sql(spec), params={"lo": span["min"].as_py(),
                                                   "hi": span["max"].as_py()}).to_arrow_table()
    blobs = stored.column("tensors").combine_chunks()
    blob_of = {place: i for i, place in enumerate(stored.column("cache_row").to_pylist())}
    found: dict[str, ScenarioFeatures] = {}
    for row in rows.to_pylist():
        scenario_id = row["scenario_id"]
        if len(row["track_ids"]) != row["num_agents"] or row["cache_row"] not in blob_of:
            continue
        try:
            blob = memoryview(blobs[blob_of[row["cache_row"]]].as_buffer())
            arrays = decode_arrays(blob, row["num_agents"], row["num_lanes"], scenario_id, spec.steps)
        except FeatureError:
            continue
        found[scenario_id] = ScenarioFeatures(
            scenario_id=scenario_id,
            city=row["city"],
            focal_track_id=row["focal_track_id"],
            ingested_at=row["source_ingested_at"],
            origin_xy=(float(row["origin_x"]), float(row["origin_y"])),
            theta=float(row["theta"]),
            track_ids=list(row["track_ids"]),
            arrays=arrays,
        )
    return found


def cached_or_extracted(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str],
                        ranges: StorageRanges | None = None, task: str | FeatureTask = SINGLE_AGENT,
                        ) -> tuple[list[ScenarioFeatures], list[FeatureFailure]]:
    """What `extract_batch(con, scenario_ids, ranges, task)` gives (the features in the order of
    `scenario_ids`, and the scenarios that cannot be featurised), the scenarios with current cached
    features read from the cache (`current_features`) and only the others extracted."""
    spec = feature_task(task)
    ids = list(scenario_ids)
    cached = current_features(con, ids, spec) if ids else {}
    missing = [i for i in ids if i not in cached]
    extracted, failures = extract_batch(con, missing, ranges, spec) if missing else ([], [])
    by_id = cached | {f.scenario_id: f for f in extracted}
    return [by_id[i] for i in ids if i in by_id], failures
