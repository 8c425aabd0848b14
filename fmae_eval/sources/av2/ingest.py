"""Ingest of Argoverse 2 scenario folders: discovery failures, the scenarios already present, and
the worker-process readers (readers.py), fed to the one writing loop (fmae_eval/ingest/loop.py)."""

from __future__ import annotations

import contextlib
import importlib
import threading
from collections.abc import Callable, Iterator

import duckdb

from fmae_eval.failures import IngestFailure
from fmae_eval.ingest.loop import (
    IngestConfig,
    IngestSummary,
    ReadChunk,
    default_workers,
    run_ingest,
)
from fmae_eval.ingest.parts import UNSEEN_NOTE, staging_folder
from fmae_eval.ingest.tables import TableBatch
from fmae_eval.ingest.writer import existing_scenario_ids
from fmae_eval.sources.av2.discover import ScenarioSource, unusable_name
from fmae_eval.sources.av2.readers import read_all, read_all_on_ray, remove_stale_spill_folders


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
    return run_ingest(con, config, lambda: av2_chunks(con, sources, config), on_done)


def av2_chunks(con: duckdb.DuckDBPyConnection, sources: list[ScenarioSource],
               config: IngestConfig) -> Iterator[ReadChunk]:
    """The chunks of `sources` for the writing loop: the discovery failures and the scenarios
    already present first, then what the reader processes read."""
    remove_stale_spill_folders()
    warm_up = _import_in_background("pandas")
    return _av2_chunks(con, sources, config, warm_up)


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


def _av2_chunks(
    con: duckdb.DuckDBPyConnection,
    sources: list[ScenarioSource],
    config: IngestConfig,
    warm_up: threading.Thread,
) -> Iterator[ReadChunk]:
    todo, found = _discover_failures(sources)
    skipped = 0
    if not config.replace:
        present = existing_scenario_ids(con, (s.scenario_id for s in todo))
        skipped = len(present)
        todo = [s for s in todo if s.scenario_id not in present]
    if found or skipped:
        yield ReadChunk(None, found, len(found) + skipped, skipped_present=skipped, at_once=True)
    if config.engine.is_ray:
        warm_up.join()
        with staging_folder(con) as folder:
            unseen = 0
            for staged, failures, num_sources in read_all_on_ray(todo, config.engine, folder, config.steps):
                if isinstance(staged, TableBatch):  # a worker that could not see the folder
                    unseen += 1
                    yield ReadChunk(staged, failures, num_sources)
                else:
                    yield ReadChunk(None, failures, num_sources, staged=staged)
            notes = [UNSEEN_NOTE.format(count=unseen, folder=folder)] if unseen else []
            yield ReadChunk(None, [], 0, at_once=True, notes=notes)  # the last parts written while their folder is there
        return
    for tables, failures, num_sources in read_all(todo, config.workers or default_workers(), warm_up):
        yield ReadChunk(tables, failures, num_sources)
