"""Features built away from the database (`fmae features build --engine ray`, docs/cluster.md), and the cache
rows every build writes (`feature_rows`).

The driver reads each batch's raw rows with plain scans of the three tables the extractor reads (`raw_batch`:
one select per table, the batch's scenarios and the columns the features use, as Arrow); a Ray task loads
them into an in-memory DuckDB of its own under the same table names and runs the local extractor over it
(`extract_batch`: the same SQL, the same numpy, an unknown type's failure named from the same rows), then
encodes the cache rows (`featurise`). Only the Arrow tables travel, through Ray's object store, so the
workers need no shared filesystem; the driver's share per scenario is the scan and the insert of the rows.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass

import duckdb
import pyarrow as pa

from fmae_eval.database.sandbox import open_duckdb
from fmae_eval.database.transaction import registered
from fmae_eval.features import constants
from fmae_eval.features.extract import ScenarioFeatures, extract_batch
from fmae_eval.features.fetch import StorageRanges
from fmae_eval.features.sample import FeatureFailure, encode_tensors

# the columns of lane_segments no extractor reads (the map's topology and heights): not sent to the tasks
UNREAD_LANE_COLUMNS: tuple[str, ...] = (
    "left_lane_mark_type", "right_lane_mark_type", "left_boundary_z", "right_boundary_z", "centerline_z",
    "successors", "predecessors", "left_neighbor_id", "right_neighbor_id",
)
_IDS = "_fmae_raw_ids"
_ALL_ROWS = {"object_lo": 0, "object_hi": (1 << 62) - 1, "lane_lo": 0, "lane_hi": (1 << 62) - 1}


def feature_rows(features: Sequence[ScenarioFeatures], now: dt.datetime, version: int) -> pa.Table:
    """The cache rows (scenario_features / scenario_features_multiagent) of `features`, built at `now`."""
    return pa.table({
        "scenario_id": pa.array([f.scenario_id for f in features], pa.string()),
        "feature_version": pa.array([version] * len(features), pa.int32()),
        "city": pa.array([f.city for f in features], pa.string()),
        "focal_track_id": pa.array([f.focal_track_id for f in features], pa.string()),
        "num_agents": pa.array([f.num_agents for f in features], pa.int32()),
        "num_lanes": pa.array([f.num_lanes for f in features], pa.int32()),
        "origin_x": pa.array([f.origin_xy[0] for f in features], pa.float64()),
        "origin_y": pa.array([f.origin_xy[1] for f in features], pa.float64()),
        "theta": pa.array([f.theta for f in features], pa.float64()),
        "track_ids": pa.array([f.track_ids for f in features], pa.list_(pa.string())),
        "tensors": pa.array([encode_tensors(f.arrays) for f in features], pa.binary()),
        "source_ingested_at": pa.array([f.ingested_at for f in features], pa.timestamp("us")),
        "built_at": pa.array([now] * len(features), pa.timestamp("us")),
    })


@dataclass(frozen=True)
class RawBatch:
    """A batch's raw rows as the driver read them (`raw_batch`), what a task featurises (`featurise`)."""

    scenario_ids: list[str]
    task: str  # the feature task's name (fmae_eval/features/constants.py)
    scenarios: pa.Table
    object_states: pa.Table
    lane_segments: pa.Table


def raw_batch(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str], ranges: StorageRanges | None,
              spec: constants.FeatureTask) -> RawBatch:
    """The rows of `scenario_ids` in scenarios, object_states and lane_segments (the columns the extractor
    reads), each scan limited to the batch's rowid span where `ranges` gives it."""
    ids = list(scenario_ids)
    params = ranges.params(ids) if ranges is not None else _ALL_ROWS
    wanted = f"scenario_id in (select scenario_id from {_IDS})"
    with registered(con, **{_IDS: pa.table({"scenario_id": pa.array(ids, pa.string())})}):
        scenarios = con.sql(f"select * from scenarios where {wanted}").to_arrow_table()
        objects = con.sql(f"select * from object_states where {wanted} and rowid between $lo and $hi",
                          params={"lo": params["object_lo"], "hi": params["object_hi"]}).to_arrow_table()
        lanes = con.sql(f"select * exclude ({', '.join(UNREAD_LANE_COLUMNS)}) from lane_segments "
                        f"where {wanted} and rowid between $lo and $hi",
                        params={"lo": params["lane_lo"], "hi": params["lane_hi"]}).to_arrow_table()
    return RawBatch(ids, spec.name, scenarios, objects, lanes)


def featurise(raw: RawBatch) -> tuple[pa.Table, list[FeatureFailure]]:
    """Ray task: the cache rows and failures of a raw batch, computed by the local extractor over the rows in
    an in-memory DuckDB (no database file, no filesystem)."""
    spec = constants.feature_task(raw.task)
    con = open_duckdb(":memory:", read_only=False, closed=True)
    try:
        tables = {"scenarios": raw.scenarios, "object_states": raw.object_states, "lane_segments": raw.lane_segments}
        with registered(con, **{f"_fmae_raw_{name}": rows for name, rows in tables.items()}):
            for name in tables:
                con.execute(f"create table {name} as select * from _fmae_raw_{name}")
        features, failures = extract_batch(con, raw.scenario_ids, None, spec)
    finally:
        con.close()
    return feature_rows(features, dt.datetime.now(), spec.version), failures
