"""`fmae ingest`: scenarios read by a source (fmae_eval/sources: AV2 files in worker processes,
windows of MCAP logs and ROS 2 bags) and written in batches by one loop (`run_ingest`).

Stopping: Ctrl-C or SIGTERM stops the run between two batch transactions (a batch being
written is finished first) and `IngestStopped` says how many scenarios were committed; so does
a database or disk that fails.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import duckdb

from fmae_eval.database.transaction import scoped_settings
from fmae_eval.defaults import INGEST_MEMORY_LIMIT
from fmae_eval.errors import FmaeError
from fmae_eval.failures import DatabaseWriteFailed, IngestFailure, record_failures
from fmae_eval.ingest.engine import Engine
from fmae_eval.ingest.parts import StagedBatch, write_staged
from fmae_eval.ingest.steps import AV2_STEPS, StepLayout
from fmae_eval.ingest.tables import TableBatch
from fmae_eval.ingest.writer import write_batch
from fmae_eval.stopping import StopRequest, WorkStopped, signals_deferred, stop_on_signals, stopped_by

EXIT_DATABASE_FAILED = 2


class IngestStopped(WorkStopped):
    """The run stopped before the end (Ctrl-C, SIGTERM, a failing database or disk); the message
    says what was kept. `exit_code`: 130 after Ctrl-C, 143 after SIGTERM, 2 for the database.
    Not an FmaeError: the command reports it with its own exit code."""


MIN_MEMORY_LIMIT_BYTES = 16e6  # below this DuckDB cannot insert a batch of lane segments
MAX_MEMORY_LIMIT_BYTES = 1e12


@dataclass(frozen=True)
class IngestConfig:
    """How ingest runs: replace or skip present scenarios; readers, batch size; DuckDB memory, threads, WAL limit."""
    replace: bool = False
    workers: int = 0  # reader processes; 0 means one per CPU core
    batch_size: int = 256
    memory_limit: str = INGEST_MEMORY_LIMIT  # DuckDB's buffer pool during ingest (fmae_eval/defaults.py)
    duckdb_threads: int = 1
    checkpoint_threshold: str = "256MB"  # WAL size that triggers a checkpoint during ingest
    steps: StepLayout = AV2_STEPS  # the source's step layout (fmae_eval/ingest/steps.py)
    engine: Engine = Engine()  # where the reading runs (engine.py); the writing is always this process's

    def check(self) -> None:
        """Raises FmaeError unless `memory_limit` is a size between 16MB and 1TB and the engine can run."""
        self.engine.check()
        match = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([KMGT]?)(i?)B", self.memory_limit.strip(), flags=re.IGNORECASE)
        if match is None:
            raise FmaeError(f"--memory-limit {self.memory_limit!r} is not a size such as 128MB or 1GB")
        number, prefix, binary = match.groups()
        power = "KMGT".index(prefix.upper()) + 1 if prefix else 0
        size = float(number) * (1024 if binary else 1000) ** power
        if not MIN_MEMORY_LIMIT_BYTES <= size <= MAX_MEMORY_LIMIT_BYTES:
            raise FmaeError(f"--memory-limit {self.memory_limit!r}: give between 16MB and 1TB (default "
                            f"{IngestConfig.memory_limit}; DuckDB needs some room to insert a batch)")


@dataclass
class IngestSummary:
    """What an ingest did: scenarios ingested, skipped, failed, seconds, and counts and notes for the summary."""
    ingested: int = 0
    skipped_present: int = 0
    failures: list[IngestFailure] = field(default_factory=list)
    seconds: float = 0.0  # from opening the database to closing it
    inference_only: int = 0  # of the ingested, scenarios without a future (no ground truth)
    no_focal: int = 0  # windows of logs without an eligible focal track (not errors; not written)
    frames: int = 0  # frames of logs read
    notes: list[str] = field(default_factory=list)  # what the summary says beside the counts (a log without an ego)

    @property
    def failed(self) -> int:
        """How many scenarios failed."""
        return len(self.failures)

    def failures_by_stage(self) -> Counter:
        """Failures counted per stage."""
        return Counter(f.stage for f in self.failures)


@dataclass
class ReadChunk:
    """What a source hands the writing loop: scenarios read (or None), failures found, and counts.

    `done`: progress units finished with this chunk (scenarios for AV2, frames for a log);
    `at_once`: write what is pending now (failures found before any reading); `staged`: scenarios a Ray
    task staged as parts instead of sending `tables` (fmae_eval/ingest/parts.py), screened already.
    """

    tables: TableBatch | None
    failures: list[IngestFailure]
    done: int
    skipped_present: int = 0
    no_focal: int = 0
    frames: int = 0
    at_once: bool = False
    notes: list[str] = field(default_factory=list)
    staged: StagedBatch | None = None


def default_workers() -> int:
    """The CPU cores this process may run on (at least 1)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def run_ingest(
    con: duckdb.DuckDBPyConnection,
    config: IngestConfig,
    chunks: Callable[[], Iterable[ReadChunk]],
    on_done: Callable[[int], None] | None = None,
) -> IngestSummary:
    """Writes the scenarios of `chunks()` in batches of config.batch_size, one transaction each,
    recording every failure in ingest_errors; the one writing loop of every source.

    Raises IngestStopped (saying how many scenarios this run committed, all of them whole) on
    Ctrl-C or SIGTERM, and when the database or its disk fails; no false failure is recorded then.
    """
    config.check()
    summary = IngestSummary()
    with stop_on_signals() as stop:
        try:
            with _ingest_settings(con, config):
                return _write_all(con, chunks(), config, on_done, summary, stop)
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


@contextlib.contextmanager
def engine_joined(config: IngestConfig) -> Iterator[None]:
    """The run's engine joined for what is inside (`Engine.joined`: Ray started or joined, or nothing
    for the local engine); entered before the database is opened, so that a cluster that cannot be
    reached leaves no database file. Ctrl-C or SIGTERM while Ray starts, or after it and before the
    writing loop takes over the signals (while the database opens), raise IngestStopped: a signal never
    falls through to the default action (a SIGTERM would kill the process without its one line)."""
    with contextlib.ExitStack() as joined, stop_on_signals() as stop:
        try:
            joined.enter_context(config.engine.joined())
        except BaseException as exc:
            stopped = stopped_by(exc, stop)
            if stopped is None:
                raise
            raise IngestStopped(f"{stopped.how} while Ray started: nothing was written; run the same "
                                "command again", stopped.exit_code) from None
        try:
            yield
        except WorkStopped:
            raise  # the writing loop's own stop, with what it kept
        except BaseException as exc:
            stopped = stopped_by(exc, stop)
            if stopped is None:
                raise
            raise IngestStopped(f"{stopped.how} before any scenario was written; run the same command again",
                                stopped.exit_code) from None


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
    with scoped_settings(con, settings):  # restored afterwards, on a failure too
        yield


def _write_all(
    con: duckdb.DuckDBPyConnection,
    chunks: Iterable[ReadChunk],
    config: IngestConfig,
    on_done: Callable[[int], None] | None,
    summary: IngestSummary,
    stop: StopRequest,
) -> IngestSummary:
    pending: list[TableBatch] = []
    pending_staged: list[StagedBatch] = []
    pending_failures: list[IngestFailure] = []
    pending_done = 0

    def written(scenarios: tuple[dict, ...], write: Callable[[], list[IngestFailure]]) -> None:
        try:
            write_failures = write()
        except DatabaseWriteFailed as exc:
            summary.ingested += exc.committed
            raise
        summary.ingested += len(scenarios) - len(write_failures)
        failed = {f.scenario_id for f in write_failures}
        summary.inference_only += sum(
            1 for s in scenarios if s["scenario_id"] not in failed and s["num_timesteps"] < config.steps.total
        )
        pending_failures.extend(write_failures)

    def flush() -> None:
        """Writes the pending scenarios and records the pending failures with them, in one go
        that Ctrl-C does not cut: the summary always counts exactly what was committed."""
        nonlocal pending, pending_staged, pending_failures, pending_done
        with signals_deferred():
            if pending:
                batch = TableBatch.of(pending)
                written(batch.scenarios, lambda: write_batch(con, batch, config.replace, config.steps))
            if pending_staged:
                staged = pending_staged
                written(tuple(s for part in staged for s in part.scenarios),
                        lambda: write_staged(con, staged, config.replace, config.steps))
            record_failures(con, pending_failures)  # one insert per batch, however many failed
            summary.failures.extend(pending_failures)
            if on_done:
                on_done(pending_done)
            pending, pending_staged, pending_failures, pending_done = [], [], [], 0

    for chunk in chunks:
        stop.check()  # a stop whose exception was lost where it landed (in a DuckDB query) stops here
        pending_failures.extend(chunk.failures)
        if chunk.tables is not None:
            pending.append(chunk.tables)
        if chunk.staged is not None:
            pending_staged.append(chunk.staged)
        pending_done += chunk.done
        summary.skipped_present += chunk.skipped_present
        summary.no_focal += chunk.no_focal
        summary.frames += chunk.frames
        summary.notes.extend(chunk.notes)
        if chunk.at_once or sum(len(p) for p in pending) + sum(len(p) for p in pending_staged) >= config.batch_size:
            flush()
    stop.check()
    if pending_done or pending_failures:
        flush()
    return summary
