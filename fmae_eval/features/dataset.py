"""Reading cached features: `load_features`, `read_cached` (a split in memory) and `FeatureDataset`.

Everything here opens the database read-only, so any number of processes (DataLoader
workers, several trainings, predict) may read at once -- but not while `fmae features build`
(the one writer) runs: DuckDB allows one writing process *or* many read-only ones.
`FeatureDataset` therefore never holds a connection across a fork: with ``preload=True`` it
reads everything once and closes the file; otherwise each process opens its own read-only
connection on first use.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import duckdb
import numpy as np
import pyarrow as pa
import torch.utils.data

from fmae_eval.database.db import Database
from fmae_eval.database.transaction import registered
from fmae_eval.features import constants
from fmae_eval.features.cache import split_scenario_ids
from fmae_eval.features.sample import AV2_LAYOUT, FeatureError, decode_tensors, make_sample
from fmae_eval.tasks import SINGLE_AGENT

_IDS = "_fmae_feature_read_ids"
_SHOWN = 3

# A database to open read-only for the call, or a connection the caller already holds.
Source = Database | duckdb.DuckDBPyConnection


@contextmanager
def _connection(source: Source) -> Iterator[duckdb.DuckDBPyConnection]:
    if isinstance(source, Database):
        with source.reader() as con:
            yield con
        return
    yield source


def _read_sql(columns: str, spec: constants.FeatureTask) -> str:
    return f"""
select i.pos, i.scenario_id, s.scenario_id is not null as ingested, f.scenario_id is not null as built,
       f.feature_version, f.source_ingested_at = s.ingested_at as same_ingest, e.error, {columns}
from {_IDS} i
left join scenarios s on s.scenario_id = i.scenario_id
left join {spec.table} f on f.scenario_id = i.scenario_id
left join (select scenario_id, source_ingested_at, first(error) as error from feature_errors
           where feature_version = $version and coalesce(task, '{SINGLE_AGENT}') = '{spec.name}'
           group by all) e
    on e.scenario_id = i.scenario_id and e.source_ingested_at is not distinct from s.ingested_at
order by i.pos
"""


_META = "f.city, f.num_agents, f.num_lanes, f.origin_x, f.origin_y, f.theta, f.track_ids"


def _problem(row: dict, spec: constants.FeatureTask) -> tuple[str, str] | None:
    """(kind, reason) for a scenario without current features, None when they are current."""
    version = spec.version
    if not row["ingested"]:
        return "missing", "not in the database"
    if row["error"] is not None:
        return "failed", f"cannot be featurised: {row['error']}"
    if not row["built"]:
        return "missing", "no cached features" + (f" of the {spec.task.qualifier} task" if spec.task.qualifier else "")
    if row["feature_version"] != version:
        return "stale", f"features of extractor version {row['feature_version']}, this one is {version}"
    if not row["same_ingest"]:
        return "stale", "features older than the scenario's latest ingest"
    return None


def _check(rows: list[dict], skip_failed: bool, db_hint: str,
           spec: constants.FeatureTask = constants.FEATURE_TASKS[SINGLE_AGENT]) -> list[int]:
    """Indices of rows with current features; FeatureError naming the others and the fix."""
    problems = [(i, _problem(r, spec)) for i, r in enumerate(rows)]
    bad = [(i, p) for i, p in problems if p is not None and not (skip_failed and p[0] == "failed")]
    if bad:
        shown = "; ".join(f"scenario {rows[i]['scenario_id']}: {reason}" for i, (_, reason) in bad[:_SHOWN])
        more = f" (and {len(bad) - _SHOWN} more)" if len(bad) > _SHOWN else ""
        raise FeatureError(
            f"{len(bad)} of {len(rows)} scenarios have no current features: {shown}{more}; "
            f"run `fmae features build --db {db_hint}`{spec.task.task_flag} "
            "(and `fmae ingest` for scenarios not in the database)"
        )
    return [i for i, p in problems if p is None]


def _target_ids(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str] | None, split: str | None) -> list[str]:
    if scenario_ids is not None:
        return list(scenario_ids)
    return split_scenario_ids(con, split)


def _query(con: duckdb.DuckDBPyConnection, ids: Sequence[str], columns: str,
           spec: constants.FeatureTask = constants.FEATURE_TASKS[SINGLE_AGENT]) -> pa.Table:
    wanted = pa.table({"scenario_id": pa.array(list(ids), pa.string()),
                       "pos": pa.array(np.arange(len(ids), dtype=np.int64))})
    with registered(con, **{_IDS: wanted}):
        return con.sql(_read_sql(columns, spec), params={"version": spec.version}).to_arrow_table()


def _db_hint(source: Source) -> str:
    return str(source) if isinstance(source, Database) else "DB"


@dataclass(frozen=True)
class CachedFeatures:
    """Cached features of many scenarios in memory: one byte buffer and per-scenario metadata.

    One contiguous numpy buffer (not a Python object per scenario) so forked DataLoader
    workers share it without copy-on-write page faults from reference counting.
    """

    scenario_ids: list[str]
    cities: list[str]
    track_ids: list[list[str]]
    num_agents: np.ndarray  # (S,)
    num_lanes: np.ndarray  # (S,)
    origin: np.ndarray  # (S, 2) float64, world frame
    theta: np.ndarray  # (S,) float64
    offsets: np.ndarray  # (S + 1,) byte offsets into buffer
    buffer: np.ndarray  # uint8
    skipped_failed: list[str]  # scenarios left out because they cannot be featurised (split reads)
    steps: tuple[int, int] = AV2_LAYOUT  # (history, future) steps of the task's samples

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def sample(self, i: int) -> dict[str, Any]:
        """Sample `i` as the model contract's dict (tensors decoded from the buffer)."""
        blob = self.buffer[self.offsets[i] : self.offsets[i + 1]]
        tensors = decode_tensors(blob, int(self.num_agents[i]), int(self.num_lanes[i]), self.scenario_ids[i],
                                 self.steps)
        return make_sample(tensors, scenario_id=self.scenario_ids[i], city=self.cities[i], track_ids=self.track_ids[i],
                           origin_xy=(float(self.origin[i, 0]), float(self.origin[i, 1])), theta=float(self.theta[i]))


def _cached_from_table(table: pa.Table, keep: list[int], skipped: list[str],
                       steps: tuple[int, int] = AV2_LAYOUT) -> CachedFeatures:
    table = table.take(pa.array(keep, pa.int64()))
    blobs = table.column("tensors").cast(pa.large_binary()).combine_chunks()
    _, offsets_buffer, data_buffer = blobs.buffers()
    offsets = np.frombuffer(offsets_buffer, dtype=np.int64)[blobs.offset : blobs.offset + len(blobs) + 1]
    data = np.frombuffer(data_buffer, dtype=np.uint8) if data_buffer is not None else np.zeros(0, np.uint8)

    def column(name: str) -> np.ndarray:
        return table.column(name).to_numpy()

    return CachedFeatures(
        scenario_ids=table.column("scenario_id").to_pylist(),
        cities=table.column("city").to_pylist(),
        track_ids=table.column("track_ids").to_pylist(),
        num_agents=column("num_agents").astype(np.int64),
        num_lanes=column("num_lanes").astype(np.int64),
        origin=np.stack([column("origin_x"), column("origin_y")], axis=1).reshape(-1, 2),
        theta=column("theta").astype(np.float64),
        offsets=offsets - offsets[0] if len(offsets) else np.zeros(1, np.int64),
        buffer=data[offsets[0] : offsets[-1]] if len(offsets) else data,
        skipped_failed=skipped,
        steps=steps,
    )


def read_cached(source: Source, scenario_ids: Sequence[str] | None = None, split: str | None = None,
                task: str | constants.FeatureTask = SINGLE_AGENT) -> CachedFeatures:
    """Cached features of `scenario_ids` (in that order), or of every scenario of `split` (sorted by id);
    `task` "multi-agent" reads the multi-agent task's cache.

    Raises FeatureError if any requested scenario lacks current features. For a split read,
    scenarios whose build failed (see feature_errors) are left out and listed in skipped_failed.
    """
    spec = constants.feature_task(task)
    with _connection(source) as con:
        ids = _target_ids(con, scenario_ids, split)
        table = _query(con, ids, f"{_META}, f.tensors", spec)
    rows = table.drop_columns(["tensors", "track_ids"]).to_pylist()
    keep = _check(rows, skip_failed=scenario_ids is None, db_hint=_db_hint(source), spec=spec)
    kept = set(keep)
    skipped = [r["scenario_id"] for i, r in enumerate(rows) if i not in kept]
    return _cached_from_table(table, keep, skipped, spec.steps)


def load_features(source: Source, scenario_ids: Sequence[str] | None = None,
                  split: str | None = None, task: str | constants.FeatureTask = SINGLE_AGENT,
                  ) -> list[dict[str, Any]]:
    """Cached samples of `scenario_ids` (or of a split) as dicts of tensors; see read_cached."""
    cached = read_cached(source, scenario_ids, split, task)
    return [cached.sample(i) for i in range(len(cached))]


class FeatureDataset(torch.utils.data.Dataset):
    """Cached samples as a torch Dataset, for any number of read-only reader processes.

    Args:
        db: the fmae database file.
        scenario_ids / split: which scenarios (default: every scenario; a split read leaves
            out scenarios that cannot be featurised, see `skipped_failed`).
        preload: read every sample into memory now and close the file (fast; memory is about
            64 KiB per real AV2 scenario), or read each batch from the file in the process that asks for it.

    Raises FeatureError at construction when a requested scenario has no current features.
    Use with ``DataLoader(..., collate_fn=fmae_eval.models.batch.collate)``.
    """

    def __init__(self, db: Database, scenario_ids: Sequence[str] | None = None, split: str | None = None,
                 preload: bool = True, task: str | constants.FeatureTask = SINGLE_AGENT) -> None:
        self.db = db
        self.spec = constants.feature_task(task)
        self._cached: CachedFeatures | None = None
        self._con: duckdb.DuckDBPyConnection | None = None
        self._con_pid: int | None = None
        if preload:
            self._cached = read_cached(self.db, scenario_ids, split, self.spec)
            self.scenario_ids = self._cached.scenario_ids
            self.skipped_failed = self._cached.skipped_failed
            return
        with _connection(self.db) as con:
            ids = _target_ids(con, scenario_ids, split)
            rows = _query(con, ids, _META, self.spec).drop_columns(["track_ids"]).to_pylist()
        keep = _check(rows, skip_failed=scenario_ids is None, db_hint=str(self.db), spec=self.spec)
        self.scenario_ids = [rows[i]["scenario_id"] for i in keep]
        self.skipped_failed = sorted(set(ids) - set(self.scenario_ids))

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def _connection(self) -> duckdb.DuckDBPyConnection:
        if self._con is None or self._con_pid != os.getpid():  # a forked worker opens its own
            self._con = self.db.connect(read_only=True)
            self._con_pid = os.getpid()
        return self._con

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        """A whole batch in one query (the DataLoader calls this when it exists)."""
        if self._cached is not None:
            return [self._cached.sample(i) for i in indices]
        ids = [self.scenario_ids[i] for i in indices]
        table = _query(self._connection(), ids, f"{_META}, f.tensors", self.spec)
        rows = table.drop_columns(["tensors", "track_ids"]).to_pylist()
        keep = _check(rows, skip_failed=False, db_hint=str(self.db), spec=self.spec)
        cached = _cached_from_table(table, keep, [], self.spec.steps)
        return [cached.sample(i) for i in range(len(cached))]

    def close(self) -> None:
        """Closes this process's connection, if it opened one."""
        if self._con is not None and self._con_pid == os.getpid():
            self._con.close()
        self._con = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_con"] = None  # connections do not travel to spawned workers
        state["_con_pid"] = None
        return state
