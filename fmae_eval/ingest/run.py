"""`fmae ingest av2`: read scenarios in worker processes, write them in batches."""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import duckdb

from fmae_eval.ingest.av2 import IngestFailure, TableBatch, read_av2_chunk
from fmae_eval.ingest.discover import ScenarioSource
from fmae_eval.ingest.writer import existing_scenario_ids, record_failures, write_batch

READ_CHUNK = 16  # scenarios per reader task: one pair of tables crosses the process boundary per chunk
IN_FLIGHT_PER_WORKER = 3


@dataclass(frozen=True)
class IngestConfig:
    replace: bool = False
    workers: int = 0  # reader processes; 0 means one per CPU core
    batch_size: int = 256
    memory_limit: str = "256MB"  # DuckDB's buffer pool during ingest
    duckdb_threads: int = 1


@dataclass
class IngestSummary:
    ingested: int = 0
    skipped_present: int = 0
    failures: list[IngestFailure] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return len(self.failures)

    def failures_by_stage(self) -> Counter:
        return Counter(f.stage for f in self.failures)


def default_workers() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _read_all(
    sources: list[ScenarioSource], workers: int
) -> Iterator[tuple[TableBatch | None, list[IngestFailure], int]]:
    """(good scenarios, failures, number of sources) per chunk of READ_CHUNK sources, in order."""
    chunks = [sources[i : i + READ_CHUNK] for i in range(0, len(sources), READ_CHUNK)]
    if workers <= 1 or len(chunks) < 2:
        for chunk in chunks:
            yield (*read_av2_chunk(chunk), len(chunk))
        return
    context = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with context.Pool(workers) as pool:
        # a bounded window of chunks in flight: readers never run far ahead of the writer, so
        # memory stays flat however many scenarios there are
        in_flight: deque = deque()
        for chunk in chunks:
            in_flight.append((len(chunk), pool.apply_async(read_av2_chunk, (chunk,))))
            if len(in_flight) >= IN_FLIGHT_PER_WORKER * workers:
                size, result = in_flight.popleft()
                yield (*result.get(), size)
        while in_flight:
            size, result = in_flight.popleft()
            yield (*result.get(), size)


def ingest_av2(
    con: duckdb.DuckDBPyConnection,
    sources: list[ScenarioSource],
    config: IngestConfig,
    on_done: Callable[[int], None] | None = None,
) -> IngestSummary:
    """Ingests `sources`; every failure is recorded in ingest_errors and in the summary."""
    summary = IngestSummary()
    # rows carry their source order in row_index/lane_index, so DuckDB may write them in any order,
    # which lets large inserts go straight to the data file instead of through the WAL
    con.execute("set preserve_insertion_order = false")
    # written blocks need not stay cached: a bounded buffer pool keeps memory flat however many
    # scenarios a run ingests
    con.execute(f"set memory_limit = '{config.memory_limit}'")
    # the reader processes keep the cores busy; a second DuckDB thread only adds contention
    # (measured: about 1.5 ms of CPU less per scenario with one)
    con.execute(f"set threads = {config.duckdb_threads}")
    seen: dict[str, ScenarioSource] = {}
    todo: list[ScenarioSource] = []
    for source in sources:
        if source.scenario_id in seen:
            summary.failures.append(
                IngestFailure(
                    str(source.parquet_path),
                    source.scenario_id,
                    "discover",
                    f"scenario id also found at {seen[source.scenario_id].parquet_path}; pass only one copy",
                )
            )
            continue
        seen[source.scenario_id] = source
        todo.append(source)
    if not config.replace:
        present = existing_scenario_ids(con, (s.scenario_id for s in todo))
        summary.skipped_present = len(present)
        todo = [s for s in todo if s.scenario_id not in present]
    record_failures(con, summary.failures)
    if on_done and (summary.failures or summary.skipped_present):
        on_done(len(summary.failures) + summary.skipped_present)

    workers = config.workers or default_workers()
    pending: list[TableBatch] = []
    pending_sources = 0

    def flush() -> None:
        nonlocal pending, pending_sources
        if not pending:  # every scenario of these chunks failed to read
            if on_done:
                on_done(pending_sources)
            pending_sources = 0
            return
        batch = TableBatch.of(pending)
        write_failures = write_batch(con, batch, config.replace)
        record_failures(con, write_failures)
        summary.failures.extend(write_failures)
        summary.ingested += len(batch) - len(write_failures)
        if on_done:
            on_done(pending_sources)
        pending, pending_sources = [], 0

    for tables, failures, num_sources in _read_all(todo, workers):
        record_failures(con, failures)
        summary.failures.extend(failures)
        if tables is not None:
            pending.append(tables)
        pending_sources += num_sources
        if sum(len(p) for p in pending) >= config.batch_size:
            flush()
    if pending_sources:
        flush()
    return summary
