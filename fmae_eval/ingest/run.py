"""`fmae ingest av2`: read scenarios in worker processes, write them in batches.

Stopping: Ctrl-C or SIGTERM stops the run between two batch transactions (a batch being
written is finished first) and `IngestStopped` says how many scenarios were committed; so does
a database or disk that fails. Reader processes die with the process that started them, even
when it is killed outright, and a later run removes the spill folder such a run left behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import importlib
import multiprocessing as mp
import os
import re
import shutil
import signal
import sys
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
from fmae_eval.ingest.discover import ScenarioSource, unusable_name
from fmae_eval.ingest.tables import IngestFailure, TableBatch, one_line
from fmae_eval.ingest.writer import DatabaseWriteFailed, existing_scenario_ids, record_failures, write_batch
from fmae_eval.stopping import signals_deferred, stop_on_signals, stopped_by

READ_CHUNK = 16  # scenarios per reader task: one pair of tables crosses the process boundary per chunk
IN_FLIGHT_PER_WORKER = 10  # chunks per reader: enough to keep reading through a batch insert
EXIT_DATABASE_FAILED = 2


class IngestStopped(Exception):
    """The run stopped before the end (Ctrl-C, SIGTERM, a failing database or disk); the message
    says what was kept. `exit_code`: 130 after Ctrl-C, 143 after SIGTERM, 2 for the database.
    Not an FmaeError: the command reports it with its own exit code."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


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


def _write_ipc(table: pa.Table, path: Path) -> None:
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)


def _failure_of(source: ScenarioSource, exc: BaseException) -> IngestFailure:
    return IngestFailure(str(source.parquet_path), source.scenario_id, "read_tracks", one_line(exc))


def _read_safely(sources: list[ScenarioSource]) -> tuple[TableBatch | None, list[IngestFailure]]:
    """read_av2_chunk, which turns bad input into failures; should it raise all the same (a bug),
    each scenario is read alone, so that only the culprit fails, and with that exception."""
    try:
        return read_av2_chunk(sources)
    except Exception:  # noqa: BLE001
        pass
    batches, failures = [], []
    for source in sources:
        try:
            batch, found = read_av2_chunk([source])
        except Exception as exc:  # noqa: BLE001 - one scenario's failure, not the run's
            failures.append(_failure_of(source, exc))
            continue
        failures.extend(found)
        if batch is not None:
            batches.append(batch)
    return TableBatch.concat(batches), failures


def _read_chunk_to_files(
    sources: list[ScenarioSource], folder: str, index: int
) -> tuple[_Spilled | TableBatch | None, list[IngestFailure]]:
    """Reader-process task: one chunk read, its tables spilled to `folder` (or, if they cannot be
    spilled, say the folder is full, sent back pickled: slower, never a failure)."""
    batch, failures = _read_safely(sources)
    if batch is None:
        return None, failures
    objects, lanes = Path(folder) / f"{index}-object_states.arrow", Path(folder) / f"{index}-lane_segments.arrow"
    try:
        _write_ipc(batch.object_states, objects)
        _write_ipc(batch.lane_segments, lanes)
    except Exception:  # noqa: BLE001 - OSError for a full folder, ArrowException for a table IPC cannot hold
        objects.unlink(missing_ok=True)
        lanes.unlink(missing_ok=True)
        return batch, failures
    return _Spilled(batch.scenarios, batch.object_rows, batch.lane_rows, str(objects), str(lanes)), failures


SHM_MIN_FREE_BYTES = 512 * 2**20  # the in-flight window needs ~70 MB; containers often give /dev/shm 64 MB
SPILL_PREFIX = "fmae-ingest-"
_SPILL_OWNER = re.compile(rf"{re.escape(SPILL_PREFIX)}(\d+)-")
SHM = Path("/dev/shm")


def _spill_folder(shm: Path = SHM) -> tempfile.TemporaryDirectory:
    """A folder for the readers' chunk files: in shared memory when it has room, else the temp dir.
    Its name carries this process's id, so that a later run can tell when its owner is gone."""
    base = None
    if shm.is_dir() and os.access(shm, os.W_OK):
        stats = os.statvfs(shm)
        if stats.f_bavail * stats.f_frsize >= SHM_MIN_FREE_BYTES:
            base = str(shm)
    return tempfile.TemporaryDirectory(prefix=f"{SPILL_PREFIX}{os.getpid()}-", dir=base)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:  # a zombie has exited; only its exit status waits for its parent
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat[stat.rindex(")") + 2 :].split(" ", 1)[0] != "Z"
    except (OSError, ValueError):
        return True


def remove_stale_spill_folders(bases: list[Path] | None = None) -> list[Path]:
    """Removes the spill folders of ingest runs that died without cleaning up (killed with SIGKILL,
    say) and returns them; folders of live processes, and folders named otherwise, stay."""
    removed = []
    for base in bases if bases is not None else [SHM, Path(tempfile.gettempdir())]:
        try:
            folders = list(base.glob(f"{SPILL_PREFIX}*"))
        except OSError:
            continue
        for folder in folders:
            owner = _SPILL_OWNER.match(folder.name)
            if owner is None or not folder.is_dir() or _process_alive(int(owner.group(1))):
                continue
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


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
            yield (*_read_safely(chunk), len(chunk))
        return
    context = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    # objects alive now are never garbage: frozen, the cyclic collector neither scans them in
    # this process nor, by touching them, copies the pages the forked readers share
    gc.freeze()
    try:
        yield from _read_in_processes(chunks, workers, context)
    finally:
        gc.unfreeze()


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int) -> None:
    """Asks Linux to kill this process when its parent dies, however it dies (SIGKILL included)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def _reader_init(parent_pid: int) -> None:
    gc.disable()  # a reader's objects are freed by reference counting (see av2._no_cyclic_gc)
    # Ctrl-C reaches the whole process group; the parent decides what it means and stops the
    # readers itself. SIGTERM keeps its default: a reader told to end simply ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _die_with_parent(parent_pid)


def _read_in_processes(
    chunks: list[list[ScenarioSource]], workers: int, context: mp.context.BaseContext
) -> Iterator[tuple[TableBatch | None, list[IngestFailure], int]]:
    with _spill_folder() as folder:
        # the readers are forked by this thread (fork start method: all at the first submit), which
        # lives as long as the pool: PR_SET_PDEATHSIG follows the forking thread, not the process
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_reader_init, initargs=(os.getpid(),)
        )
        try:
            # a bounded window of chunks in flight keeps memory flat however many scenarios there
            # are; it is deep enough that the readers keep going while the writer inserts a batch
            window = IN_FLIGHT_PER_WORKER * workers
            in_flight: deque = deque()

            def receive() -> tuple[TableBatch | None, list[IngestFailure], int]:
                chunk, future = in_flight.popleft()
                try:
                    spilled, failures = future.result()
                    return _received(spilled), failures, len(chunk)
                except BrokenProcessPool:
                    # which chunk killed it is unknown: every chunk in flight fails alike
                    in_reach = len(chunk) + sum(len(c) for c, _ in in_flight)
                    raise FmaeError(
                        f"a reader process died (killed by the system, out of memory?) while reading one of "
                        f"the {in_reach} scenarios from {chunk[0].parquet_path} on; the batch being written "
                        "was not committed, earlier ones were: run the same command again to go on"
                    ) from None
                except Exception:  # noqa: BLE001 - the chunk's result did not arrive (a bug): read it here
                    return (*_read_safely(chunk), len(chunk))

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
    """Ingests `sources`; every failure of a scenario is recorded in ingest_errors and in the summary.

    Raises IngestStopped (saying how many scenarios this run committed, all of them whole) on
    Ctrl-C or SIGTERM, and when the database or its disk fails; no false failure is recorded then.
    """
    config.check()
    remove_stale_spill_folders()
    warm_up = _import_in_background("pandas")
    summary = IngestSummary()
    with stop_on_signals() as stop:
        try:
            with _ingest_settings(con, config):
                return _ingest(con, sources, config, on_done, warm_up, summary)
        except DatabaseWriteFailed as exc:
            raise IngestStopped(
                f"{exc}; {_kept(summary)}; free space or fix the disk, then run the same command again to go on",
                EXIT_DATABASE_FAILED,
            ) from None
        except BaseException as exc:
            stopped = stopped_by(exc, stop)
            if stopped is None:
                raise
            raise IngestStopped(
                f"{stopped.how}: {_kept(summary)}; run the same command again to go on", stopped.exit_code
            ) from None


def _kept(summary: IngestSummary) -> str:
    return (
        f"{summary.ingested} scenarios committed by this run are kept, each whole; "
        "the scenarios not yet committed were not written"
    )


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

    def restore() -> None:
        for name, value in previous.items():
            con.execute(f"set {name} = '{value}'")

    for name, value in settings.items():
        con.execute(f"set {name} = '{value}'")
    try:
        yield
    except BaseException:
        # on the way out of a failure (a database DuckDB invalidated refuses even this): the
        # failure is what the user must see
        with contextlib.suppress(Exception):
            restore()
        raise
    restore()


def _discover_failures(sources: list[ScenarioSource]) -> tuple[list[ScenarioSource], list[IngestFailure]]:
    """The sources to read, and the failures found before reading: a path that is not UTF-8 (the
    database stores text), or a scenario id given twice."""
    failures = []
    seen: dict[str, ScenarioSource] = {}
    todo: list[ScenarioSource] = []
    for source in sources:
        bad_name = unusable_name(source)
        if bad_name is not None:
            failures.append(bad_name)
            continue
        if source.scenario_id in seen:
            failures.append(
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
    return todo, failures


def _ingest(
    con: duckdb.DuckDBPyConnection,
    sources: list[ScenarioSource],
    config: IngestConfig,
    on_done: Callable[[int], None] | None,
    warm_up: threading.Thread,
    summary: IngestSummary,
) -> IngestSummary:
    todo, found = _discover_failures(sources)
    if not config.replace:
        present = existing_scenario_ids(con, (s.scenario_id for s in todo))
        summary.skipped_present = len(present)
        todo = [s for s in todo if s.scenario_id not in present]
    with signals_deferred():
        record_failures(con, found)
        summary.failures.extend(found)
    if on_done and (summary.failures or summary.skipped_present):
        on_done(len(summary.failures) + summary.skipped_present)

    workers = config.workers or default_workers()
    pending: list[TableBatch] = []
    pending_failures: list[IngestFailure] = []
    pending_sources = 0

    def flush() -> None:
        """Writes the pending scenarios and records the pending failures with them, in one go
        that Ctrl-C does not cut: the summary always counts exactly what was committed."""
        nonlocal pending, pending_failures, pending_sources
        with signals_deferred():
            if pending:
                batch = TableBatch.of(pending)
                try:
                    write_failures = write_batch(con, batch, config.replace)
                except DatabaseWriteFailed as exc:
                    summary.ingested += exc.committed
                    raise
                summary.ingested += len(batch) - len(write_failures)
                pending_failures.extend(write_failures)
            record_failures(con, pending_failures)  # one insert per batch, however many failed
            summary.failures.extend(pending_failures)
            if on_done:
                on_done(pending_sources)
            pending, pending_failures, pending_sources = [], [], 0

    for tables, failures, num_sources in _read_all(todo, workers, warm_up):
        pending_failures.extend(failures)
        if tables is not None:
            pending.append(tables)
        pending_sources += num_sources
        if sum(len(p) for p in pending) >= config.batch_size:
            flush()
    if pending_sources:
        flush()
    return summary
