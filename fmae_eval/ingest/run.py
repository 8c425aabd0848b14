"""`fmae ingest av2`: read scenarios in worker processes, write them in batches."""

from __future__ import annotations

import contextlib
import gc
import importlib
import multiprocessing as mp
import os
import re
import tempfile
import threading
from collections import Counter, deque
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import pyarrow as pa

from fmae_eval.errors import FmaeError
from fmae_eval.ingest.av2 import read_av2_chunk
from fmae_eval.ingest.discover import ScenarioSource
from fmae_eval.ingest.tables import IngestFailure, TableBatch
from fmae_eval.ingest.writer import existing_scenario_ids, record_failures, write_batch

READ_CHUNK = 16  # scenarios per reader task: one pair of tables crosses the process boundary per chunk
IN_FLIGHT_PER_WORKER = 10  # chunks per reader: enough to keep reading through a batch insert


@dataclass(frozen=True)
class IngestConfig:
    replace: bool = False
    workers: int = 0  # reader processes; 0 means one per CPU core
    batch_size: int = 256
    memory_limit: str = "128MB"  # DuckDB's buffer pool during ingest (measured: 64MB slows the inserts, 256MB does not speed them)
    duckdb_threads: int = 1
    checkpoint_threshold: str = "256MB"  # WAL size that triggers a checkpoint during ingest

    def check(self) -> None:
        if not re.fullmatch(r"\d+(\.\d+)?\s*[KMGT]i?B", self.memory_limit.strip(), flags=re.IGNORECASE):
            raise FmaeError(f"--memory-limit {self.memory_limit!r} is not a size such as 128MB or 1GB")


@dataclass
class IngestSummary:
    ingested: int = 0
    skipped_present: int = 0
    failures: list[IngestFailure] = field(default_factory=list)
    seconds: float = 0.0  # from opening the database to closing it

    @property
    def failed(self) -> int:
        return len(self.failures)

    def failures_by_stage(self) -> Counter:
        return Counter(f.stage for f in self.failures)


def default_workers() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@dataclass(frozen=True)
class _Spilled:
    """A chunk's tables written by a reader process as Arrow IPC files (in shared memory where
    the system has it), so that they reach the writer by memory mapping, without pickling."""

    scenarios: tuple[dict, ...]
    object_rows: tuple[int, ...]
    lane_rows: tuple[int, ...]
    object_path: str
    lane_path: str

    def load(self) -> TableBatch:
        tables = []
        for path in (self.object_path, self.lane_path):
            with pa.memory_map(path) as source:
                tables.append(pa.ipc.open_file(source).read_all())
            os.unlink(path)  # the mapping stays valid until the tables are freed
        return TableBatch(self.scenarios, tables[0], tables[1], self.object_rows, self.lane_rows)


def _write_ipc(table: pa.Table, path: Path) -> None:
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)


def _read_chunk_to_files(
    sources: list[ScenarioSource], folder: str, index: int
) -> tuple[_Spilled | TableBatch | None, list[IngestFailure]]:
    """Reader-process task: one chunk read, its tables spilled to `folder` (or, if the folder is
    full or unwritable, sent back pickled: slower, never a failure)."""
    batch, failures = read_av2_chunk(sources)
    if batch is None:
        return None, failures
    objects, lanes = Path(folder) / f"{index}-object_states.arrow", Path(folder) / f"{index}-lane_segments.arrow"
    try:
        _write_ipc(batch.object_states, objects)
        _write_ipc(batch.lane_segments, lanes)
    except OSError:
        objects.unlink(missing_ok=True)
        lanes.unlink(missing_ok=True)
        return batch, failures
    return _Spilled(batch.scenarios, batch.object_rows, batch.lane_rows, str(objects), str(lanes)), failures


SHM_MIN_FREE_BYTES = 512 * 2**20  # the in-flight window needs ~70 MB; containers often give /dev/shm 64 MB


def _spill_folder(shm: Path = Path("/dev/shm")) -> tempfile.TemporaryDirectory:
    """A folder for the readers' chunk files: in shared memory when it has room, else the temp dir."""
    base = None
    if shm.is_dir() and os.access(shm, os.W_OK):
        stats = os.statvfs(shm)
        if stats.f_bavail * stats.f_frsize >= SHM_MIN_FREE_BYTES:
            base = str(shm)
    return tempfile.TemporaryDirectory(prefix="fmae-ingest-", dir=base)


def _received(result: _Spilled | TableBatch | None) -> TableBatch | None:
    return result.load() if isinstance(result, _Spilled) else result


def _import_in_background(module: str) -> threading.Thread:
    """pyarrow imports pandas on its first array conversion, and DuckDB on its first Arrow scan
    (~0.25 s of CPU). Imported once here, while the database is opened and checked, the forked
    readers inherit it instead of each importing it again. Join before forking."""
    def load() -> None:
        with contextlib.suppress(ImportError):  # without it, pyarrow and DuckDB simply do without
            importlib.import_module(module)

    thread = threading.Thread(target=load, daemon=True)
    thread.start()
    return thread


def _read_all(
    sources: list[ScenarioSource], workers: int, warm_up: threading.Thread | None = None
) -> Iterator[tuple[TableBatch | None, list[IngestFailure], int]]:
    """(good scenarios, failures, number of sources) per chunk of READ_CHUNK sources, in order."""
    if warm_up is not None:
        warm_up.join()  # never fork while another thread may hold the import lock
    chunks = [sources[i : i + READ_CHUNK] for i in range(0, len(sources), READ_CHUNK)]
    if workers <= 1 or len(chunks) < 2:
        for chunk in chunks:
            yield (*read_av2_chunk(chunk), len(chunk))
        return
    context = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    # objects alive now are never garbage: frozen, the cyclic collector neither scans them in
    # this process nor, by touching them, copies the pages the forked readers share
    gc.freeze()
    try:
        yield from _read_in_processes(chunks, workers, context)
    finally:
        gc.unfreeze()


def _reader_init() -> None:
    gc.disable()  # a reader's objects are freed by reference counting (see av2._no_cyclic_gc)


def _read_in_processes(
    chunks: list[list[ScenarioSource]], workers: int, context: mp.context.BaseContext
) -> Iterator[tuple[TableBatch | None, list[IngestFailure], int]]:
    with _spill_folder() as folder:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_reader_init)
        try:
            # a bounded window of chunks in flight keeps memory flat however many scenarios there
            # are; it is deep enough that the readers keep going while the writer inserts a batch
            window = IN_FLIGHT_PER_WORKER * workers
            in_flight: deque = deque()

            def receive() -> tuple[TableBatch | None, list[IngestFailure], int]:
                chunk, future = in_flight.popleft()
                try:
                    spilled, failures = future.result()
                except BrokenProcessPool:
                    # which chunk killed it is unknown: every chunk in flight fails alike
                    in_reach = len(chunk) + sum(len(c) for c, _ in in_flight)
                    raise FmaeError(
                        f"a reader process died (killed by the system, out of memory?) while reading one of "
                        f"the {in_reach} scenarios from {chunk[0].parquet_path} on; the batch being written "
                        "was not committed, earlier ones were: run the same command again to go on"
                    ) from None
                return _received(spilled), failures, len(chunk)

            for index, chunk in enumerate(chunks):
                in_flight.append((chunk, pool.submit(_read_chunk_to_files, chunk, folder, index)))
                if len(in_flight) >= window:
                    yield receive()
            while in_flight:
                yield receive()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def ingest_av2(
    con: duckdb.DuckDBPyConnection,
    sources: list[ScenarioSource],
    config: IngestConfig,
    on_done: Callable[[int], None] | None = None,
) -> IngestSummary:
    """Ingests `sources`; every failure is recorded in ingest_errors and in the summary."""
    config.check()
    warm_up = _import_in_background("pandas")
    with _ingest_settings(con, config):
        return _ingest(con, sources, config, on_done, warm_up)


@contextlib.contextmanager
def _ingest_settings(con: duckdb.DuckDBPyConnection, config: IngestConfig) -> Iterator[None]:
    """DuckDB settings for bulk loading, restored afterwards (the connection may go on to queries)."""
    settings = {
        # rows carry their source order in row_index/lane_index, so DuckDB may write them in any
        # order, which lets large inserts go straight to the data file instead of through the WAL
        "preserve_insertion_order": "false",
        # written blocks need not stay cached: a bounded buffer pool keeps memory flat however
        # many scenarios a run ingests
        "memory_limit": config.memory_limit.strip(),
        # the reader processes keep the cores busy; a second DuckDB thread only adds contention
        # (measured: about 1.5 ms of CPU less per scenario with one)
        "threads": str(config.duckdb_threads),
        # FSST never wins on these columns (ids and categories compress as dictionaries), but
        # its analysis costs about 0.25 ms per scenario when the rows are written
        "disabled_compression_methods": "fsst",
        # lane segments (too few rows per batch to bypass the WAL) would otherwise trigger a
        # checkpoint after nearly every batch, each re-merging more of the table (measured:
        # 311 -> 335 scenarios/s at 5,000 scenarios, same peak memory, smaller file)
        "checkpoint_threshold": config.checkpoint_threshold,
    }
    previous = {
        name: con.execute("select current_setting(?)", [name]).fetchall()[0][0] for name in settings
    }
    try:
        for name, value in settings.items():
            con.execute(f"set {name} = '{value}'")
        yield
    finally:
        for name, value in previous.items():
            con.execute(f"set {name} = '{value}'")


def _ingest(
    con: duckdb.DuckDBPyConnection,
    sources: list[ScenarioSource],
    config: IngestConfig,
    on_done: Callable[[int], None] | None,
    warm_up: threading.Thread,
) -> IngestSummary:
    summary = IngestSummary()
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

    for tables, failures, num_sources in _read_all(todo, workers, warm_up):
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
