"""`fmae export mcap --source-timeline`: forecasts of a drive log's windows as a side-car MCAP on the
log's own timeline, to open beside the original recording in Foxglove (docs/foxglove.md).

What the database already knows, and the side-car reads: a window cut from an `mcap` or `ros2` log
(a scenario whose source is a log source of fmae_eval/sources/registry.py) has the source_uri
``LOG#TOPIC@START_NS`` (`WindowSource`: the log as ingest named it, its objects topic, the grid
time of the window's first step) and its start_timestamp_ns / end_timestamp_ns: the times of its
first and last steps on the log's 10 Hz grid (ingest aligns each frame to the nearest step of that
grid, within 30 ms; a log written at 10 Hz has its frames on it exactly). Step s of a window is at
``start_timestamp_ns + s * STEP_NS``. Frames of Autoware messages are aligned on their header stamps,
fmae-profile frames on their log times.

What it holds, on the topics of fmae_eval/exports/foxglove.py, every message at a time of the log:
at each window's current step (49), each run's forecast (as `fmae export mcap` draws it), the
ground truth, a text entity with the window's id and each run's metrics for it (`WINDOWS_TOPIC`) and
each run's metrics as JSON (`METRICS_TOPIC_PREFIX` + run, for the Plot panel); with the scene (the
default), the agents as cubes, the lanes and the transform ``map`` -> ``focal``. Windows overlap
(stride 50 < 110 steps), so each time of the log is drawn from one window: the one whose current
step is the latest at or before it, else (before the first current step) the earliest one covering
it. The focal frame then follows the focal track of the window whose forecasts are shown.

Refused, in one line, before anything is written: scenarios that were not cut from a drive log,
windows whose log times the database does not have (re-ingest the log), windows of several logs
(a side-car belongs to one recording: `--log`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import duckdb

from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX
from fmae_eval.errors import FmaeError
from fmae_eval.exports import foxglove
from fmae_eval.exports.mcap import (
    FORECAST_LIFETIME_NS,
    STEP_NS,
    ExportConfig,
    ExportSummary,
    ScenarioRows,
    SceneChannels,
    check_export,
    choose_scenarios,
    focal_index,
    read_batches,
    run_tasks,
    write_agents,
    write_forecasts,
    write_lanes,
)
from fmae_eval.files import atomic_write
from fmae_eval.ingest.logs.source import LogSource
from fmae_eval.ingest.logs.windows import WindowSource
from fmae_eval.sources.registry import SOURCES
from fmae_eval.tasks import Task
from fmae_eval.vocabulary import task_metrics

SIDECAR_METADATA = "fmae.sidecar"
SIDECAR_LIBRARY = "fmae side-car (fmae export mcap --source-timeline)"
SHOWN_LOGS = 3


def log_sources() -> list[str]:
    """The names of the registered sources that cut drive logs into windows."""
    return [name for name, source in SOURCES.items() if isinstance(source, LogSource)]


@dataclass(frozen=True)
class SourceWindow:
    """A window on its log's timeline: its step s is at ``source.start_ns + s * STEP_NS``."""

    scenario_id: str
    focal_track_id: str
    source_name: str  # the source it was ingested by (mcap, ros2)
    source: WindowSource
    num_steps: int

    def time_ns(self, step: int) -> int:
        """The log time in ns of the window's step `step`."""
        return self.source.start_ns + step * STEP_NS

    @property
    def current_ns(self) -> int:
        """The log time of the window's current step (49), where its forecasts are drawn."""
        return self.time_ns(AV2_CURRENT_TIMESTEP_INDEX)


def _reingest(config: ExportConfig, source_name: str, log: str) -> str:
    return f"re-ingest its log: `fmae ingest {source_name} {log} --replace --db {config.db}`"


def source_window(config: ExportConfig, row: tuple) -> SourceWindow:
    """The window of a scenarios row (id, focal, source, source_uri, start ns, end ns); FmaeError when the
    database does not say which times of its log it was cut from."""
    scenario_id, focal, source_name, uri, start, end = row
    where = WindowSource.parse(uri)
    if where is None or start is None or end is None or where.start_ns != start or end < start \
            or (end - start) % STEP_NS:
        log = where.log if where is not None else uri
        raise FmaeError(f"scenario {scenario_id}: the database does not say which times of its log it was cut from "
                        f"(source_uri {uri!r}, start {start}, end {end}); {_reingest(config, source_name, log)}")
    return SourceWindow(scenario_id, focal, source_name, where, (end - start) // STEP_NS + 1)


_COLUMNS = "scenario_id, focal_track_id, source, source_uri, start_timestamp_ns, end_timestamp_ns"


def _counted(items: dict[str, int]) -> str:
    shown = [f"{name} ({n})" for name, n in list(items.items())[:SHOWN_LOGS]]
    more = f" and {len(items) - SHOWN_LOGS} more" if len(items) > SHOWN_LOGS else ""
    return ", ".join(shown) + more


def choose_windows(con: duckdb.DuckDBPyConnection, config: ExportConfig,
                   chosen: list[str] | None) -> list[SourceWindow]:
    """The windows of the chosen scenarios (ids, a split's `chosen`, or with --log alone every window of
    that log), in time order; FmaeError for scenarios not cut from a drive log, windows without their
    log times, or windows of several logs."""
    logs = log_sources()
    if config.scenario_ids or chosen is not None:
        ids = [p.scenario_id for p in choose_scenarios(con, config, chosen)]
        rows = con.execute(f"select {_COLUMNS} from scenarios where list_contains($ids, scenario_id)",
                           {"ids": ids}).fetchall()
        other = [r for r in rows if r[2] not in logs]
        if other:
            sources: dict[str, int] = {}
            for r in other:
                sources[r[2]] = sources.get(r[2], 0) + 1
            first = f"scenario {other[0][0]}" + (f" and {len(other) - 1} more" if len(other) > 1 else "")
            raise FmaeError(f"{first} did not come from a drive log (source {_counted(sources)}; --source-timeline "
                            f"draws the windows of {' or '.join(logs)} logs on their log's timeline): export them "
                            "without --source-timeline, or choose one log's windows with --log LOG")
    else:
        rows = con.execute(f"select {_COLUMNS} from scenarios where list_contains($logs, source)",
                           {"logs": logs}).fetchall()
    windows = [source_window(config, r) for r in rows]
    by_log: dict[str, int] = {}
    for w in windows:
        by_log[w.source.log] = by_log.get(w.source.log, 0) + 1
    if config.source_log is not None:
        wanted = config.source_log
        names = {log for log in by_log if log == wanted} or {log for log in by_log if Path(log).name == wanted}
        if len(names) != 1:
            found = f"its logs: {_counted(by_log)}" if by_log else "no window of a drive log was chosen"
            what = "several logs are named" if names else "no window of the log"
            raise FmaeError(f"--log {wanted}: {what} {wanted} among the scenarios chosen; {found}")
        windows = [w for w in windows if w.source.log in names]
    elif len(by_log) > 1:
        raise FmaeError(f"the scenarios come from {len(by_log)} logs: {_counted(by_log)}; a side-car is on the "
                        "timeline of one recording: add --log LOG")
    if not windows:
        raise FmaeError(f"{config.db}: no window of a drive log ({', '.join(logs)}) to export; ingest one with "
                        f"`fmae ingest mcap LOG --db {config.db}`")
    return sorted(windows, key=lambda w: (w.source.start_ns, w.scenario_id))


def ownership(windows: list[SourceWindow]) -> list[list[int]]:
    """Per window, the steps it draws (in order): each time of the log belongs to the window whose
    current step is the latest at or before it, else to the earliest covering it."""
    owner: dict[int, tuple[tuple[int, int], int]] = {}
    for i, w in enumerate(windows):
        for step in range(w.num_steps):
            t = w.time_ns(step)
            key = (1, w.current_ns) if t >= w.current_ns else (0, -w.source.start_ns)
            if t not in owner or key > owner[t][0]:
                owner[t] = (key, i)
    steps: list[list[int]] = [[] for _ in windows]
    for t, (_, i) in sorted(owner.items()):
        steps[i].append((t - windows[i].source.start_ns) // STEP_NS)
    return steps


@dataclass(frozen=True)
class SidecarPlan:
    """A checked side-car: the windows of one log in time order, the runs and their tasks."""

    config: ExportConfig
    windows: tuple[SourceWindow, ...]
    runs: tuple[str, ...]
    tasks: dict[str, Task] = field(default_factory=dict)

    @property
    def log(self) -> str:
        """The log the windows were cut from, as ingest named it."""
        return self.windows[0].source.log


def plan_sidecar(config: ExportConfig) -> SidecarPlan:
    """Checks everything (options, output path, windows and their log times, runs) before anything is written."""
    runs, chosen = check_export(config)
    with config.db.reader() as con:
        windows = choose_windows(con, config, chosen)
        tasks = run_tasks(con, runs)
    return SidecarPlan(config, tuple(windows), runs, tasks)


class SidecarWriter:
    """A plain MCAP file (no profile) of Foxglove channels, with the fmae.sidecar metadata record."""

    def __init__(self, stream: IO[bytes], metadata: dict[str, str]) -> None:
        from mcap.writer import Writer  # lazy: the mcap package loads when a log is written

        self.writer = Writer(stream)
        self.writer.start(profile="", library=SIDECAR_LIBRARY)
        self.writer.add_metadata(SIDECAR_METADATA, metadata)
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._sequence = 0

    def add_channel(self, topic: str, schema_name: str, schema_encoding: str, schema: bytes,
                    message_encoding: str) -> int:
        """A channel of `topic`; channels with the same schema share one schema record."""
        key = (schema_name, schema_encoding, schema)
        if key not in self._schemas:
            self._schemas[key] = self.writer.register_schema(schema_name, schema_encoding, schema)
        return self.writer.register_channel(topic, message_encoding, self._schemas[key])

    def write(self, channel: int, log_time_ns: int, data: bytes) -> None:
        """Writes `data` on `channel` at `log_time_ns`."""
        self.writer.add_message(channel, log_time=log_time_ns, data=data, publish_time=log_time_ns,
                                sequence=self._sequence)
        self._sequence += 1

    def finish(self) -> None:
        """Writes the summary (the indexes Foxglove seeks with)."""
        self.writer.finish()


def read_window_metrics(con: duckdb.DuckDBPyConnection, ids: list[str], runs: tuple[str, ...],
                        tasks: dict[str, Task]) -> dict[tuple[str, str], dict[str, float | None]]:
    """(run, scenario) -> the run's task's metrics of that one window (each metric's aggregate over its
    one row of the task's per-scenario view), for the scored windows of `ids`."""
    out: dict[tuple[str, str], dict[str, float | None]] = {}
    for run in runs:
        task = tasks[run]
        metrics = task_metrics(task.name)
        columns = ", ".join(f'{m.sql} as "{m.name}"' for m in metrics)
        rows = con.execute(f"select scenario_id, {columns} from {task.scenario_metrics} where run = $run and "
                           "list_contains($ids, scenario_id) group by scenario_id", {"run": run, "ids": ids}).fetchall()
        for row in rows:
            out[(run, row[0])] = {m.name: None if v is None else float(v) for m, v in zip(metrics, row[1:])}
    return out


def window_lines(scenario_id: str, runs: tuple[str, ...], metrics: dict) -> list[str]:
    """The text entity's lines under the window id: each run's metrics of the window, or "not scored"."""
    lines = []
    for run in runs:
        values = metrics.get((run, scenario_id))
        shown = ", ".join(f"{name} {v:.2f}" for name, v in values.items() if v is not None) if values else ""
        lines.append(f"{run}: {shown or 'not scored'}")
    return lines


class _Channels:
    """The side-car's channels: the scene's (forecasts, ground truth, lanes, agents, focal frame), the
    window text entity, and each run's metrics."""

    def __init__(self, writer: SidecarWriter, plan: SidecarPlan) -> None:
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import (
            SceneUpdate,  # lazy: the protobuf classes load only when a log is written
        )

        self.scene = SceneChannels(writer, list(plan.runs), plan.config.scene)
        self.windows = writer.add_channel(foxglove.WINDOWS_TOPIC, foxglove.schema_name(SceneUpdate),
                                          foxglove.SCHEMA_ENCODING, foxglove.file_descriptor_set(SceneUpdate),
                                          foxglove.MESSAGE_ENCODING)
        self.metrics = {run: writer.add_channel(
            foxglove.METRICS_TOPIC_PREFIX + run, foxglove.METRICS_SCHEMA_NAME, foxglove.JSON_SCHEMA_ENCODING,
            foxglove.metrics_schema([m.name for m in task_metrics(plan.tasks[run].name)]),
            foxglove.JSON_MESSAGE_ENCODING) for run in plan.runs}


def _write_window(writer: SidecarWriter, channels: _Channels, plan: SidecarPlan, w: SourceWindow, steps: list[int],
                  rows: ScenarioRows, metrics: dict[tuple[str, str], dict[str, float | None]],
                  summary: ExportSummary) -> None:
    scene = channels.scene
    owned = set(steps)
    if steps:
        write_lanes(scene, w.scenario_id, rows.lanes.get(w.scenario_id, []), w.time_ns(steps[0]))
    for step, cols in rows.tracks.frames(w.scenario_id, w.num_steps):
        t = w.time_ns(step)
        if step in owned and cols["track_id"] and scene.scene:
            summary.frames += 1
            write_agents(scene, w.scenario_id, w.focal_track_id, cols, t)
        if step == AV2_CURRENT_TIMESTEP_INDEX:
            write_forecasts(scene, w.scenario_id, t, rows.forecasts, rows.truth, summary, plan.tasks)
            i = focal_index(cols, w.focal_track_id)
            x, y = (0.0, 0.0) if i is None else (cols["position_x"][i], cols["position_y"][i])
            lines = window_lines(w.scenario_id, plan.runs, metrics)
            writer.write(channels.windows, t, foxglove.window_update(
                w.scenario_id, lines, x, y, t, FORECAST_LIFETIME_NS).SerializeToString())
            for run, channel in channels.metrics.items():
                values = metrics.get((run, w.scenario_id))
                if values is not None:
                    writer.write(channel, t, foxglove.metrics_message(w.scenario_id, run, values))


def write_sidecar(plan: SidecarPlan, on_progress: Callable[[int], None] | None = None) -> ExportSummary:
    """Writes the planned side-car to --out atomically (a reader sees the old file or the whole new one)."""
    began = time.perf_counter()
    config = plan.config
    windows = list(plan.windows)
    summary = ExportSummary(config.out, "", "", forecasts={run: 0 for run in plan.runs}, source_log=plan.log)
    owned = iter(ownership(windows))  # the steps each window draws, in the windows' order

    def write(con: duckdb.DuckDBPyConnection, tmp: str) -> None:
        with open(tmp, "wb") as stream:
            writer = SidecarWriter(stream, {"source_log": plan.log, "source": windows[0].source_name,
                                            "objects_topic": windows[0].source.topic, "windows": str(len(windows)),
                                            "runs": ",".join(plan.runs)})
            channels = _Channels(writer, plan)
            for batch, rows in read_batches(con, windows, plan.runs, plan.tasks):
                metrics = read_window_metrics(con, [w.scenario_id for w in batch], plan.runs, plan.tasks)
                for w in batch:
                    _write_window(writer, channels, plan, w, next(owned), rows, metrics, summary)
                    summary.scenarios += 1
                    if on_progress:
                        on_progress(1)
            writer.finish()

    with config.db.reader() as con:
        cities = con.execute("select distinct city from scenarios where list_contains($ids, scenario_id)",
                             {"ids": [w.scenario_id for w in windows[:1]]}).fetchall()
        summary.city = cities[0][0] if cities else ""
        atomic_write(config.out, lambda tmp: write(con, tmp))
    summary.seconds = time.perf_counter() - began
    return summary
