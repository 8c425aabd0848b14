"""How `fmae predict` runs: read in short spans, compute with the file closed, write once at the end.

1. Every chunk of FEATURE_CHUNK scenarios is read through its own read-only connection, closed
   again before the chunk is forecast (the next chunk is read, in a thread, while this one is
   forecast, so the reads overlap the model's work); a writer (another process's ingest, a training's
   history, `fmae sql --write`) gets the file between two chunks, and the next open waits for it
   (up to the lock wait). Between two reads the file stays free at least FREE_GAP_S (or as long
   as the last read held it, when that was shorter), which the forward pass usually covers.
2. Each chunk's forecasts go to a Parquet part in a staging folder beside the database
   (`fmae_eval.predict.staging`); memory holds two chunks (the one forecast, the next one read), not the run.
3. The run is written by one `store_staged` transaction, the only time predict holds the write
   lock. A lock still held after the wait keeps the folder and says how to write it later.

Under ``torchrun --nproc_per_node N -m fmae_eval predict ...`` the selection, in storage order,
is cut into N contiguous blocks, one per rank; every rank stages its parts in rank 0's folder,
and rank 0 writes the run once every rank has finished (gloo collectives on the CPU).
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import partial
from typing import Any, TypeVar

import duckdb
import pyarrow as pa
from rich.console import Console

from fmae_eval.database.db import Database, DatabaseLockedError
from fmae_eval.database.lockwait import LOCK_WAIT_S, waiting_connection
from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure
from fmae_eval.features.fetch import StorageRanges, storage_ranges
from fmae_eval.predict.staging import Staging
from fmae_eval.predict.store import RunInfo, RunWrite, store_staged
from fmae_eval.progress import rate_progress

FEATURE_CHUNK = 256  # scenarios featurised per read-only connection and staged per part
SQL_CHUNK = 32_768  # scenarios per connection when the forecast is one SQL query (cv): each is a scan
FREE_GAP_S = 0.6  # the file is left free at least this long (or as long as it was held) between reads,
# so a writer retrying every half second (training history, another predict's write) gets in

T = TypeVar("T")
Read = Callable[[duckdb.DuckDBPyConnection, list[str], StorageRanges], T]  # with the file open
# with the file closed: PREDICTION_COLUMNS rows, or those and the chunk's scenarios left out (each
# an IngestFailure, recorded in ingest_errors with the run)
Forecast = Callable[[T], "pa.Table | tuple[pa.Table, list[IngestFailure]]"]
# the chunks read -> their forecasts, in order (`map(forecast, chunks)`, or Ray actors')
ForecastAll = Callable[[Iterator[Any]], Iterator[Any]]


class ChunkReader:
    """Short read-only connections, each with the storage ranges, recomputed whenever the raw tables changed.
    `sql_objects`: the connections have fmae's macros and views (False: the reads use the stored tables only)."""

    def __init__(self, db: Database, wait_s: float, sql_objects: bool = True) -> None:
        self.db = db
        self.wait_s = wait_s
        self.sql_objects = sql_objects
        self._fingerprint: tuple | None = None
        self._ranges: StorageRanges | None = None
        self._closed_at: float | None = None
        self._held_s = 0.0

    @contextmanager
    def open(self) -> Iterator[tuple[duckdb.DuckDBPyConnection, StorageRanges]]:
        """A short read-only connection, after a pause that lets writers in, and the storage ranges
        (recomputed if an ingest wrote)."""
        if self._closed_at is not None:  # the model's forward pass usually takes longer: no wait then
            time.sleep(max(0.0, min(FREE_GAP_S, self._held_s) - (time.monotonic() - self._closed_at)))
        opened = time.monotonic()
        try:
            with waiting_connection(self.db, read_only=True, wait_s=self.wait_s, sql_objects=self.sql_objects) as con:
                fingerprint = con.execute(
                    "select (select count(*) from scenarios), (select max(ingested_at) from scenarios), "
                    "(select count(*) from object_states), (select count(*) from lane_segments)").fetchall()[0]
                if self._ranges is None or fingerprint != self._fingerprint:  # an ingest wrote: rows may lie elsewhere
                    self._ranges = storage_ranges(con)
                    self._fingerprint = fingerprint
                yield con, self._ranges
        finally:
            self._closed_at = time.monotonic()
            self._held_s = self._closed_at - opened


class _Ranks:
    """This process's place among torchrun's ranks (alone: rank 0 of 1, every collective a no-op)."""

    def __init__(self) -> None:
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self._dist = None
        if self.world_size > 1:
            from fmae_eval import (
                distributed,  # lazy: torch.distributed, only under torchrun; constant-velocity runs import no torch
            )

            self._dist = distributed.setup("cpu")  # gloo: forecasting runs on the CPU

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def broadcast(self, value: Any) -> Any:
        return value if self._dist is None else self._dist.broadcast_object(value)

    def gather(self, value: Any) -> list[Any]:
        return [value] if self._dist is None else self._dist.all_gather_object(value)

    def close(self) -> None:
        if self._dist is not None:
            self._dist.close()


def _block(ids: list[str], rank: int, world_size: int) -> list[str]:
    return ids[rank * len(ids) // world_size : (rank + 1) * len(ids) // world_size]


def staged_predict(db: Database, info: RunInfo, scenario_ids: list[str], read: Read, forecast: Forecast,
                   console: Console, lock_wait_s: float = LOCK_WAIT_S, chunk_size: int | None = None,
                   forecast_all: ForecastAll | None = None, sql_objects: bool = True) -> RunWrite:
    """Forecasts `scenario_ids` chunk by chunk (`read` then `forecast`) and writes run `info.run`; see
    the module docstring. Returns on every rank with the same result or the same FmaeError.
    `forecast_all`: given the chunks read (an iterator), their forecasts in the same order, made
    elsewhere (Ray actors, `fmae_eval.predict.ray_predict`) instead of by `forecast` in this process.
    `sql_objects=False`: `read` uses the stored tables only, so its connections are opened without fmae's
    macros and views (a model's feature reads: defining them is most of an open's cost)."""
    ranks = _Ranks()
    try:
        return _staged_predict(ranks, db, info, scenario_ids, read, forecast, console, lock_wait_s,
                               chunk_size or FEATURE_CHUNK, forecast_all, sql_objects)
    finally:
        ranks.close()


def _staged_predict(ranks: _Ranks, db: Database, info: RunInfo, scenario_ids: list[str], read: Read,
                    forecast: Forecast, console: Console, lock_wait_s: float, chunk_size: int,
                    forecast_all: ForecastAll | None = None, sql_objects: bool = True) -> RunWrite:
    reader = ChunkReader(db, lock_wait_s, sql_objects)
    setup: tuple[list[str], str] | str | None = None  # rank 0's: the order and the folder, or its error
    if ranks.is_main:
        try:
            with reader.open() as (_, ranges):
                order = ranges.storage_order(scenario_ids)  # neighbours on disk share a scan
            setup = (order, str(Staging.create(db).folder))
        except FmaeError as exc:
            setup = str(exc)
    setup = ranks.broadcast(setup)
    if isinstance(setup, str):
        raise FmaeError(setup)
    order, folder = setup
    staging = Staging(folder)
    mine = _block(order, ranks.rank, ranks.world_size)
    error: str | None = None
    rejected: list[IngestFailure] = []
    try:
        _stage(reader, staging, ranks, mine, read, forecast_all or partial(map, forecast), console, info.run,
               chunk_size, rejected)
    except FmaeError as exc:
        error = str(exc)
    except BaseException:
        if ranks.is_main:
            staging.remove()
        raise
    gathered = ranks.gather((error, rejected))
    errors = [e for e, _ in gathered if e is not None]
    rejected = [f for _, mine_rejected in gathered for f in mine_rejected]
    outcome: tuple[str, Any, int]
    if not ranks.is_main:
        outcome = ranks.broadcast(None)
        if outcome[0] == "error":
            failure = FmaeError(outcome[1])
            failure.exit_code = outcome[2]
            raise failure
        return outcome[1]
    if errors:
        staging.remove()
        ranks.broadcast(("error", errors[0], FmaeError.exit_code))
        raise FmaeError(errors[0])
    try:
        written = _commit(db, staging, info, lock_wait_s, rejected)
    except FmaeError as exc:
        ranks.broadcast(("error", str(exc), exc.exit_code))
        raise
    ranks.broadcast(("ok", written, 0))
    return written


def _stage(reader: ChunkReader, staging: Staging, ranks: _Ranks, ids: list[str], read: Read,
           forecast_all: ForecastAll, console: Console, run: str, chunk_size: int,
           rejected: list[IngestFailure]) -> None:
    sizes: deque[int] = deque()  # the chunks read and not yet forecast (several, when actors forecast)

    def load(chunk: list[str]) -> Any:
        with reader.open() as (con, ranges):
            return read(con, chunk, ranges)

    def payloads() -> Iterator[Any]:
        """The chunks read in order, the next one read (in a thread of its own) while this one is forecast."""
        chunks = [ids[start : start + chunk_size] for start in range(0, len(ids), chunk_size)]
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="fmae-predict-read") as pool:
            ahead = pool.submit(load, chunks[0]) if chunks else None
            for i, chunk in enumerate(chunks):
                assert ahead is not None
                payload = ahead.result()  # a read's FmaeError is raised here, in order
                ahead = pool.submit(load, chunks[i + 1]) if i + 1 < len(chunks) else None
                sizes.append(len(chunk))
                yield payload  # the file is closed while the model runs, but for the next chunk's read

    def chunks(advance: Callable[[int], None]) -> None:
        for rows in forecast_all(payloads()):
            if isinstance(rows, tuple):
                rows, left_out = rows
                rejected.extend(left_out)
            staging.add(rows, ranks.rank)  # only here: a chunk forecast twice (a retry) is staged once
            advance(sizes.popleft())

    if not ranks.is_main:
        chunks(lambda n: None)
        return
    with rate_progress("scenarios", console) as progress:
        label = f"predict {run}" + (f" (rank 0 of {ranks.world_size})" if ranks.world_size > 1 else "")
        task = progress.add_task(label, total=len(ids))
        chunks(lambda n: progress.advance(task, n))


def _commit(db: Database, staging: Staging, info: RunInfo, lock_wait_s: float,
            rejected: list[IngestFailure]) -> RunWrite:
    """The run written from the staged parts in one transaction (with the scenarios left out on the
    way); the folder removed, or kept when the database stayed locked."""
    staging.finish(info, rejected)
    try:
        with waiting_connection(db, read_only=False, wait_s=lock_wait_s) as con:
            written = store_staged(con, info, staging.parts(), rejected)
    except DatabaseLockedError as exc:
        staging.keep()
        who = f" ({exc.holder}, PID {exc.pid})" if exc.holder else ""
        raise FmaeError(
            f"{db}: still locked by another process{who} after waiting {lock_wait_s:g} s, so run {info.run} was "
            f"not written; its forecasts are kept in {staging.folder}: `fmae import parts {staging.folder} "
            f"--db {db}` writes them once the database is free (or run the same predict again)") from None
    except BaseException:
        staging.remove()
        raise
    staging.remove()
    return written
