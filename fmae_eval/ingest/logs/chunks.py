"""A log source's logs as the writing loop's chunks: each log's windows as scenarios.

A log is read as steps (stream.py, by the source's reader), cut into windows (windows.py), and
every WINDOW_CHUNK windows become one TableBatch: the same object_states and lane_segments
builders, range checks, writer, error table, progress, summary and stopping as `fmae ingest av2`.
Whatever stops a log (truncated, time going back, a schema fmae does not read) is one
ingest_errors row naming the log and where; the windows that ended before it are written, and the
next log is read.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import numpy as np

from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure, one_line
from fmae_eval.files import display_path
from fmae_eval.ingest.engine import map_in_order
from fmae_eval.ingest.lanes import ParsedMap, lanes_table
from fmae_eval.ingest.logs.stream import (
    LogProblem,
    LogReader,
    LogSettings,
    MapVersion,
    at,
)
from fmae_eval.ingest.logs.windows import (
    CURRENT_STEP,
    DEFAULT_EGO_TRACK_ID,
    DEFAULT_STRIDE_STEPS,
    HISTORY_STEPS,
    PreparedMap,
    Window,
    WindowCutter,
    WindowRows,
    WindowSource,
    cropped_lanes,
    window_rows,
    window_scenario_id,
)
from fmae_eval.ingest.loop import IngestConfig, ReadChunk
from fmae_eval.ingest.parts import UNSEEN_NOTE, stage_batch, staging_folder
from fmae_eval.ingest.tables import (
    UNSPLIT,
    BadInput,
    TableBatch,
    drivable_table,
    object_states_table,
    scenarios_table,
)
from fmae_eval.ingest.writer import existing_sources
from fmae_eval.narrow import OutOfRange

WINDOW_CHUNK = 16  # windows whose tables are built together (as ingest av2 reads 16 scenarios at a time)
LOG_HASH_HEX = 16  # hex digits of a log's content hash in the log id of a log without one
AUTO_FOCAL = "auto"

OpenReader = Callable[[Path, LogSettings], LogReader]  # a source's reader of one log


@dataclass(frozen=True)
class LogRun:
    """What the windows of a run's logs are cut with: a source's options, resolved (defaults taken,
    the map file read)."""

    source: str  # the scenarios' source column
    objects_topic: str
    no_city: str  # the error of a log without a city
    map_topic: str = ""
    split: str = UNSPLIT
    stride: int = DEFAULT_STRIDE_STEPS
    focal: str = AUTO_FOCAL  # or a track id
    city: str | None = None  # overrides the log's metadata
    ego_topic: str | None = None  # the ego's state (ROS 2 Odometry), as track ego_track_id
    map_file: Path | None = None  # a Lanelet2 map for every window (then no map topic is read)
    static_map: MapVersion | None = None  # that map, read (once per run)
    map_frame: str = "map"

    def check(self) -> None:
        """Raises FmaeError for a stride under 1 or an empty `--focal`."""
        if self.stride < 1:
            raise FmaeError(f"--stride {self.stride}: give a number of 10 Hz steps, 1 or more")
        if not self.focal:
            raise FmaeError("--focal: give auto or a track id")

    def settings(self) -> LogSettings:
        """What the reader of one log reads: the topics, the map file's map, the map frame."""
        return LogSettings(self.objects_topic, self.map_topic, ego_topic=self.ego_topic, static_map=self.static_map,
                           map_frame=self.map_frame)


def log_chunks(con: duckdb.DuckDBPyConnection, logs: list[Path], config: IngestConfig, run: LogRun,
               open_reader: OpenReader) -> Iterator[ReadChunk]:
    """The chunks of `logs`, one log after the other, each read by `open_reader`; progress counts frames."""
    seen: dict[str, str] = {}  # scenario id -> log, over this run
    if config.engine.is_ray:
        return _log_chunks_on_ray(con, logs, config, run, open_reader, seen)
    return (c for log in logs for c in _LogIngest(con, log, config, run, open_reader, seen).chunks())


@dataclass(frozen=True)
class ReadLog:
    """A Ray task's work (`--engine ray`): one log, read with the run's reader and options, its windows'
    rows staged as parts `<name>-<chunk>` in `folder` (fmae_eval/ingest/parts.py)."""

    log: Path
    config: IngestConfig
    run: LogRun
    open_reader: OpenReader
    folder: str = ""
    name: str = ""


@dataclass(frozen=True)
class LogRead:
    """What a Ray task sends back for one log: its chunks (each with its windows' keys, None for a
    chunk of the log's own failure or notes), the log id, the windows without an eligible focal track."""

    chunks: tuple[tuple[ReadChunk, tuple[CutKey, ...] | None], ...]
    log_id: str | None
    no_focal_ids: frozenset[str]


def read_log(task: ReadLog) -> LogRead:
    """Ray task: every window of one log built as a local run builds it, without the database (which
    windows are present or cut from another log is the driver's to say: `_log_chunks_on_ray`)."""
    ingest = _LogIngest(None, task.log, task.config, task.run, task.open_reader, {})
    chunks: list[tuple[ReadChunk, tuple[CutKey, ...] | None]] = []
    for chunk in ingest.chunks():
        keys = ingest.keys.pop() if ingest.keys else None
        if chunk.tables is not None:  # staged as it is cut: the task holds one chunk's rows at a time
            staged, refused = stage_batch(chunk.tables, task.folder, f"{task.name}-{len(chunks):05d}",
                                          task.config.steps)
            if not isinstance(staged, TableBatch):  # else this worker cannot see the folder: the rows go back
                chunk = dataclasses.replace(chunk, tables=None, staged=staged, failures=chunk.failures + refused)
        chunks.append((chunk, keys))
    return LogRead(tuple(chunks), ingest.log_id, frozenset(ingest.no_focal_ids))


def _log_chunks_on_ray(con: duckdb.DuckDBPyConnection, logs: list[Path], config: IngestConfig, run: LogRun,
                       open_reader: OpenReader, seen: dict[str, str]) -> Iterator[ReadChunk]:
    """The chunks of `logs`, each log read by one Ray task, screened here as the local path screens
    them (present windows skipped, windows of another log refused), in the order of the logs."""
    with staging_folder(con) as folder:
        tasks = [ReadLog(log, config, run, open_reader, str(folder), f"{index:05d}") for index, log in enumerate(logs)]
        unseen = 0
        for log, read in zip(logs, map_in_order(config.engine, read_log, tasks)):
            name = display_path(log)
            for chunk, keys in read.chunks:
                if keys is None:
                    yield chunk
                    continue
                assert read.log_id is not None  # a window was cut, so the log id was known
                failures, skipped, todo = screen(con, config.replace, seen, name, read.log_id, list(keys))
                staged = chunk.staged.only(todo) if chunk.staged is not None else None
                tables = chunk.tables  # a worker that could not see the folder sent the rows themselves
                unseen += tables is not None
                if tables is not None and len(todo) < len(keys):
                    kept = [t for t in tables.split() if t.scenario_id in todo]
                    tables = TableBatch.of(kept) if kept else None
                failures += [f for f in chunk.failures if f.scenario_id in todo]
                no_focal = sum(1 for k in keys if k.scenario_id in todo and k.scenario_id in read.no_focal_ids)
                yield ReadChunk(tables, failures, chunk.done, skipped_present=skipped, no_focal=no_focal,
                                frames=chunk.frames, notes=chunk.notes, staged=staged)
        notes = [UNSEEN_NOTE.format(count=unseen, folder=folder)] if unseen else []
        yield ReadChunk(None, [], 0, at_once=True, notes=notes)  # the last parts written while their folder is there


def content_log_id(path: Path, files: list[Path]) -> str:
    """The log id of a log without one: `<file stem>-<first LOG_HASH_HEX hex digits of the SHA-256 of
    its files' bytes>`. The bytes, not the path: two logs of one name in different folders (a
    simulator's drive.mcap) are two logs, and one file copied or moved is still the same log (its
    windows then exist from another source_uri: a collision, said, not a second copy ingested).
    Raises LogProblem when a file cannot be read."""
    digest = hashlib.sha256()
    for file in files:
        try:
            with open(file, "rb") as handle:
                for block in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(block)
        except OSError as exc:
            raise LogProblem("read_log", f"cannot read {display_path(file)} ({one_line(exc)})") from exc
    return f"{path.stem}-{digest.hexdigest()[:LOG_HASH_HEX]}"


@dataclass(frozen=True)
class CutKey:
    """Who a window is: its scenario id, source_uri and start time (what screening it needs)."""

    scenario_id: str
    source_uri: str
    start_ns: int


@dataclass
class _Cut:
    window: Window
    scenario_id: str
    source_uri: str

    @property
    def key(self) -> CutKey:
        return CutKey(self.scenario_id, self.source_uri, self.window.start_ns)


def screen(con: duckdb.DuckDBPyConnection, replace: bool, seen: dict[str, str], name: str, log_id: str,
           keys: list[CutKey]) -> tuple[list[IngestFailure], int, set[str]]:
    """Which of a chunk's windows (of log `name`) to build: (failures: a window cut from another log
    of this run, or already in the database from another source; windows skipped as present; the
    scenario ids to build). `seen`: scenario id -> log, over the run (updated)."""
    failures: list[IngestFailure] = []
    skipped = 0
    present: dict[str, str] = {}
    if keys and not replace:
        present = existing_sources(con, (k.scenario_id for k in keys))
    todo: set[str] = set()
    for key in keys:
        other = seen.setdefault(key.scenario_id, name)
        if other != name:
            failures.append(IngestFailure(key.source_uri, key.scenario_id, "discover", (
                f"the same window (log id {log_id}, start {key.start_ns} ns) was cut from {other}; give each log once")))
        elif key.scenario_id in present and present[key.scenario_id] != key.source_uri:
            failures.append(IngestFailure(key.source_uri, key.scenario_id, "discover", (
                f"the window (log id {log_id}, start {key.start_ns} ns) is already in the database from "
                f"{present[key.scenario_id]}: another log with the same log id and times; give the logs distinct "
                "log_id metadata, or --replace to take this one's")))
        elif key.scenario_id in present:
            skipped += 1
        else:
            todo.add(key.scenario_id)
    return failures, skipped, todo


@dataclass
class _LogIngest:
    con: duckdb.DuckDBPyConnection | None  # None: a Ray task, which never sees the database
    path: Path
    config: IngestConfig
    options: LogRun
    open_reader: OpenReader
    seen: dict[str, str]
    reader: LogReader = field(init=False)
    prepared: list[tuple[MapVersion, PreparedMap | BadInput]] = field(default_factory=list)  # the latest ones
    frames_reported: int = 0
    windows_cut: int = 0
    city: str | None = None
    log_id: str | None = None
    keys: list[tuple[CutKey, ...]] = field(default_factory=list)  # a Ray task's: each chunk's windows
    no_focal_ids: set[str] = field(default_factory=set)  # windows without an eligible focal track

    def __post_init__(self) -> None:
        self.reader = self.open_reader(self.path, self.options.settings())
        self.name = display_path(self.path)

    # -- identity, known once the metadata is ----------------------------------------------------

    def _city(self) -> str:
        city = self.options.city or (self.reader.metadata or {}).get("city")
        if not city:
            raise LogProblem("validate", self.options.no_city)
        return city

    def _log_id(self) -> str:
        """The metadata's log_id; a log without one: its file name's stem and a hash of its bytes (see
        `content_log_id`), computed once."""
        if self.log_id is None:
            self.log_id = (self.reader.metadata or {}).get("log_id") or content_log_id(
                self.path, self.reader.content_files())
        return self.log_id

    def _ego(self) -> str:
        return (self.reader.metadata or {}).get("ego_track_id") or DEFAULT_EGO_TRACK_ID

    # -- the chunks --------------------------------------------------------------------------------

    def chunks(self) -> Iterator[ReadChunk]:
        pending: list[_Cut] = []
        try:
            self.reader.open()
            cutter = WindowCutter(self.options.stride)
            for event in self.reader.events():
                for window in cutter.take(event):
                    pending.append(self._cut(window))
                    if len(pending) >= WINDOW_CHUNK:
                        yield self._chunk(pending)
                        pending = []
            if cutter.num_steps < HISTORY_STEPS:
                raise LogProblem("validate", f"the log is {cutter.num_steps} steps long at 10 Hz "
                                             f"({self.reader.counts.frames} frames); a window needs at least "
                                             f"{HISTORY_STEPS}")
            pending.extend(self._cut(w) for w in cutter.finish())
            yield self._chunk(pending)
        except LogProblem as problem:
            if pending:
                yield self._chunk(pending)
            kept = f"; the {self.windows_cut} windows that end before it were cut as usual" if self.windows_cut else ""
            frames = self._frames_done()
            yield ReadChunk(None, [IngestFailure(self.name, None, problem.stage, f"{problem.error}{kept}")],
                            frames, frames=frames, notes=self.reader.notes)
        else:
            if self.reader.notes:
                yield ReadChunk(None, [], 0, notes=self.reader.notes)
        finally:
            self.reader.close()

    def _cut(self, window: Window) -> _Cut:
        if self.city is None:
            self.city = self._city()  # the windows need it; a log without one stops at its first window
        self.windows_cut += 1
        scenario_id = window_scenario_id(self._log_id(), window.start_ns, len(window.steps))
        return _Cut(window, scenario_id, WindowSource(self.name, self.options.objects_topic, window.start_ns).uri)

    def _frames_done(self) -> int:
        done = self.reader.counts.frames - self.frames_reported
        self.frames_reported = self.reader.counts.frames
        return done

    def _chunk(self, cuts: list[_Cut]) -> ReadChunk:
        if self.con is None:  # a Ray task: every window built; the driver screens them (`_log_chunks_on_ray`)
            self.keys.append(tuple(c.key for c in cuts))
            failures: list[IngestFailure] = []
            skipped, todo = 0, cuts
        else:
            failures, skipped, todo_ids = screen(self.con, self.config.replace, self.seen, self.name,
                                                 self._log_id(), [c.key for c in cuts])
            todo = [c for c in cuts if c.scenario_id in todo_ids]
        no_focal = 0
        parts: list[tuple[_Cut, WindowRows, PreparedMap]] = []
        for cut in todo:
            window = cut.window
            if window.bad is not None:
                failures.append(self._failure(cut, "validate", window.bad))
                continue
            prepared = self._prepared(window.map, cut)
            if isinstance(prepared, IngestFailure):
                failures.append(prepared)
                continue
            try:
                rows = window_rows(window, None if self.options.focal == AUTO_FOCAL else self.options.focal,
                                   self._ego())
            except OutOfRange as exc:
                failures.append(self._failure(cut, "validate", str(exc)))
                continue
            if rows is None:
                no_focal += 1
                self.no_focal_ids.add(cut.scenario_id)
                continue
            parts.append((cut, rows, prepared))
        tables = self._tables(parts, failures)
        frames = self._frames_done()
        return ReadChunk(tables, failures, frames, skipped_present=skipped, no_focal=no_focal, frames=frames)

    def _map_uri(self, cut: _Cut) -> str:
        if self.options.map_file is not None:
            return display_path(self.options.map_file)
        version = cut.window.map
        assert version is not None  # a window without a map failed in _prepared, before its tables
        return f"{self.name}#{self.options.map_topic}@{version.time_ns}"

    def _failure(self, cut: _Cut, stage: str, error: str) -> IngestFailure:
        return IngestFailure(cut.source_uri, cut.scenario_id, stage, error)

    def _prepared(self, version: MapVersion | None, cut: _Cut) -> PreparedMap | IngestFailure:
        if version is None:
            return self._failure(cut, "read_map", f"no lane map on {self.options.map_topic} at or before the "
                                                  f"window's current step ({cut.window.steps[CURRENT_STEP].time_ns} ns)")
        prepared = next((p for v, p in self.prepared if v is version), None)
        if prepared is None:
            prepared = self._prepare(version)
            self.prepared = [*self.prepared[-1:], (version, prepared)]  # windows only move forward in time
        if isinstance(prepared, BadInput):
            return self._failure(cut, prepared.stage, prepared.error)
        return prepared

    def _prepare(self, version: MapVersion) -> PreparedMap | BadInput:
        where = (display_path(self.options.map_file) if self.options.map_file is not None else
                 f"map {self.options.map_topic} at {at(version.time_ns, version.offset)}")
        if version.lanes is None:
            return BadInput("read_map", version.bad or where)
        try:
            table, bad = lanes_table([ParsedMap(where, version.lanes)], [""])
        except Exception as exc:
            return BadInput("read_map", f"malformed {where}: {one_line(exc)}")
        if bad:
            return bad[0]
        return PreparedMap.of(table).with_drivable(version.drivable)

    def _tables(self, parts: list[tuple[_Cut, WindowRows, PreparedMap]], failures: list[IngestFailure]) -> TableBatch | None:
        if not parts:
            return None
        crops = [prepared.crop(rows.focal_xy) for _, rows, prepared in parts]
        scenarios = []
        for (cut, rows, _), crop in zip(parts, crops):
            steps = cut.window.steps
            scenarios.append({
                "scenario_id": cut.scenario_id,
                "split": self.options.split,
                "city": self.city,
                "focal_track_id": rows.focal_track_id,
                "source": self.options.source,
                "source_uri": cut.source_uri,
                "map_uri": self._map_uri(cut),
                "num_timesteps": len(np.unique(rows.rows.timestep)),
                "num_tracks": rows.num_tracks,
                "num_lane_segments": len(crop),
                "start_timestamp_ns": steps[0].time_ns,
                "end_timestamp_ns": steps[-1].time_ns,
            })
        try:
            scenarios_table(scenarios)
        except OutOfRange as exc:  # a value of one window does not fit: find it, keep the others
            keep = []
            for i, scenario in enumerate(scenarios):
                try:
                    scenarios_table([scenario])
                    keep.append(i)
                except OutOfRange as one:
                    failures.append(self._failure(parts[i][0], "validate", str(one)))
            if not keep:
                return None
            parts, crops, scenarios = [parts[i] for i in keep], [crops[i] for i in keep], [scenarios[i] for i in keep]
            del exc
        ids = [cut.scenario_id for cut, _, _ in parts]
        states = object_states_table(ids, [rows.rows for _, rows, _ in parts])
        lanes = cropped_lanes([prepared for _, _, prepared in parts], crops, ids)
        areas = [prepared.crop_drivable(rows.focal_xy) for _, rows, prepared in parts]
        return TableBatch(tuple(scenarios), states, lanes, tuple(len(rows.rows) for _, rows, _ in parts),
                          tuple(len(c) for c in crops), drivable_table(ids, areas), tuple(len(a) for a in areas))

