"""Reader processes of `fmae ingest`: chunks of scenarios read and validated in parallel.

Each reader task reads READ_CHUNK scenarios and hands their tables to the writing process as
Arrow IPC files in a spill folder (shared memory where there is room), memory mapped there
instead of pickled. Readers die with the process that started them, however it ends (Linux
PR_SET_PDEATHSIG), and ignore Ctrl-C, which the writing process handles; the spill folder is
named after its owner's PID, so a later run removes the folder of a run that was killed.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing as mp
import os
import signal
import tempfile
import threading
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure, one_line
from fmae_eval.files import remove_orphans
from fmae_eval.ingest.engine import Engine, map_in_order
from fmae_eval.ingest.parts import StagedBatch, stage_batch
from fmae_eval.ingest.steps import AV2_STEPS, StepLayout
from fmae_eval.ingest.tables import TableBatch
from fmae_eval.processes import die_with_parent
from fmae_eval.sources.av2.discover import ScenarioSource
from fmae_eval.sources.av2.scenario import read_av2_chunk

READ_CHUNK = 16  # scenarios per reader task: one pair of tables crosses the process boundary per chunk
IN_FLIGHT_PER_WORKER = 10  # chunks per reader: enough to keep reading through a batch insert


@dataclass(frozen=True)
class _Spilled:
    """A chunk's tables written by a reader process as Arrow IPC files (in shared memory where
    the system has it), so that they reach the writer by memory mapping, without pickling."""

    scenarios: tuple[dict, ...]
    object_rows: tuple[int, ...]
    lane_rows: tuple[int, ...]
    object_path: str
    lane_path: str
    drivable_areas: pa.Table | None = None  # small: sent pickled
    drivable_rows: tuple[int, ...] | None = None

    def load(self) -> TableBatch:
        tables = []
        for path in (self.object_path, self.lane_path):
            with pa.memory_map(path) as source:
                tables.append(pa.ipc.open_file(source).read_all())
            os.unlink(path)  # the mapping stays valid until the tables are freed
        return TableBatch(self.scenarios, tables[0], tables[1], self.object_rows, self.lane_rows, self.drivable_areas,
                          self.drivable_rows)


def _write_ipc(table: pa.Table, path: Path) -> None:
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)


def _failure_of(source: ScenarioSource, exc: BaseException) -> IngestFailure:
    return IngestFailure(str(source.parquet_path), source.scenario_id, "read_tracks", one_line(exc))


def _read_safely(sources: list[ScenarioSource]) -> tuple[TableBatch | None, list[IngestFailure]]:
    """read_av2_chunk, which turns bad input into failures; should it raise all the same (a bug),
    each scenario is read alone, so that only the culprit fails, and with that exception."""
    with contextlib.suppress(Exception):
        return read_av2_chunk(sources)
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
    return _Spilled(batch.scenarios, batch.object_rows, batch.lane_rows, str(objects), str(lanes), batch.drivable_areas,
                    batch.drivable_rows), failures


SHM_MIN_FREE_BYTES = 512 * 2**20  # the in-flight window needs ~70 MB; containers often give /dev/shm 64 MB
SPILL_PREFIX = "fmae-ingest-"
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


def remove_stale_spill_folders(bases: list[Path] | None = None) -> list[Path]:
    """Removes the spill folders of ingest runs that died without cleaning up (killed with SIGKILL,
    say) and returns them; folders of live processes, and folders named otherwise, stay."""
    removed = []
    for base in bases if bases is not None else [SHM, Path(tempfile.gettempdir())]:
        removed.extend(remove_orphans(base, SPILL_PREFIX, keep=lambda entry: not entry.is_dir()))
    return removed


def _received(result: _Spilled | TableBatch | None) -> TableBatch | None:
    return result.load() if isinstance(result, _Spilled) else result


def read_all(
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


@dataclass(frozen=True)
class StageTask:
    """A Ray task's work (`--engine ray`): one chunk of sources, read and staged as the parts `name` in
    `folder` (fmae_eval/ingest/parts.py)."""

    sources: list[ScenarioSource]
    folder: str
    name: str
    steps: StepLayout = AV2_STEPS


def read_to_parts(task: StageTask) -> tuple[StagedBatch | TableBatch | None, list[IngestFailure]]:
    """Ray task: the chunk read as the local readers read it (`_read_safely`), screened as the writer screens
    it and staged as Arrow IPC parts (the same names if Ray runs it again); what was staged (the rows themselves
    where this worker cannot see the folder: `stage_batch`) and the failures."""
    batch, failures = _read_safely(task.sources)
    staged, refused = stage_batch(batch, task.folder, task.name, task.steps)
    return staged, failures + refused


def read_all_on_ray(sources: list[ScenarioSource], engine: Engine, folder: Path, steps: StepLayout = AV2_STEPS
                    ) -> Iterator[tuple[StagedBatch | TableBatch | None, list[IngestFailure], int]]:
    """As `read_all`, each chunk of READ_CHUNK sources read by a Ray task (`--engine ray`) with the same
    reader (`_read_safely`) and staged in `folder` (`read_to_parts`): what each staged, in order, for the one
    writer to load."""
    chunks = [sources[i : i + READ_CHUNK] for i in range(0, len(sources), READ_CHUNK)]
    tasks = [StageTask(chunk, str(folder), f"{index:07d}", steps) for index, chunk in enumerate(chunks)]
    # every result taken, so that the engine's generator ends here (Ray shut down in order), not when collected
    for index, (staged, failures) in enumerate(map_in_order(engine, read_to_parts, tasks)):
        yield staged, failures, len(chunks[index])


def _reader_init(parent_pid: int) -> None:
    gc.disable()  # a reader's objects are freed by reference counting (see av2._no_cyclic_gc)
    # Ctrl-C reaches the whole process group; the parent decides what it means and stops the
    # readers itself. SIGTERM keeps its default: a reader told to end simply ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent(parent_pid)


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
