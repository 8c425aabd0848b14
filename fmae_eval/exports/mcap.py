"""`fmae export mcap`: ingested scenarios as one MCAP log in the fmae profile, with Foxglove scenes.

The timeline. Scenarios are written one after another, in the order given (`--scenario`) or
by start time then id (`--split`). Scenario k's step s is at log time
``T0 + (slot_0 + ... + slot_{k-1} + s) * STEP_NS``: T0 is the first scenario's own
``start_timestamp_ns`` (0 when unknown), steps are 100 ms apart (10 Hz), and a scenario's slot
is its steps plus at least GAP_NUM_TIMESTEPS empty frames, rounded up to a multiple of
SLOT_ALIGN_NUM_TIMESTEPS (a 110-step scenario takes 150 steps, 15 s). So log times only
increase, the objects topic runs at 10 Hz from the first frame to the last (the gaps are frames
without objects), and every scenario starts on a window start of `fmae ingest mcap`'s default
stride (50 steps), which cuts each exported scenario back out as a window of its own. Scenarios
are not kept at their own timestamps: AV2 scenarios come from unrelated drives, and the windows
of one ingested log overlap (stride 50 < 110 steps), so their frames cannot share one timeline.

Metadata. A log is one drive in one city: the profile's ``fmae`` record names one city, and the
ingest gives it to every window, so scenarios of several cities are refused (`--city` narrows a
split to one). ``log_id`` is `--log-id`, else the scenario id when one scenario is exported,
else ``fmae-export-`` and 16 hex digits of the SHA-256 of the ids in timeline order (the same
export gives the same log id). Each scenario also gets a metadata record ``fmae.scenario``
(its id, split, focal track, source, original start time and its start in this log).

The map. Each scenario's lane segments are written on the latched map topic at its first
frame's log time (before the frame), replacing the previous scenario's.

Foxglove (topics in `fmae_eval.exports.foxglove`): unless ``scene=False``, lanes at each
scenario's start, one cube per object every frame, the focal track's pose as the frame
``focal``; at the current step (49) the focal ground truth (steps 50..109) and, for each run,
its forecast modes, both with a lifetime covering the future (60 steps and half a step). A run
is drawn as its task's forecasts are (`Task.joint`): a single-agent run's modes of the focal track
as one entity; a joint (multi-agent) run's worlds as one entity each, a line strip per actor, the
most probable world marked and every world's probability labelled; with a joint run the ground
truth shows every scored track's future too (the union of the runs' tasks' ground-truth views).

`--source-timeline` (fmae_eval/exports/source_timeline.py) writes instead a side-car on the
timeline of the drive log the windows were cut from.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeVar

import duckdb
import numpy as np

from fmae_eval.constants import (
    AV2_CURRENT_TIMESTEP_INDEX,
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_SAMPLING_HZ,
)
from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection, select_scenario_ids
from fmae_eval.errors import FmaeError
from fmae_eval.exports import foxglove
from fmae_eval.exports.mcap_rows import (
    Tracks,
    lane_segment,
    read_forecasts,
    read_ground_truth,
    read_lanes,
)
from fmae_eval.files import atomic_write
from fmae_eval.metrics import check_runs
from fmae_eval.sources.mcap.profile import (
    MAP_TOPIC,
    OBJECTS_TOPIC,
    Frame,
    ProfileWriter,
)
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task

STEP_NS = round(1e9 / AV2_SAMPLING_HZ)
GAP_NUM_TIMESTEPS = 40  # at least 4 s of empty frames between two scenarios
SLOT_ALIGN_NUM_TIMESTEPS = 50  # `fmae ingest mcap`'s default stride: scenarios start on its window starts
FORECAST_LIFETIME_NS = AV2_FUTURE_NUM_TIMESTEPS * STEP_NS + STEP_NS // 2  # from step 49 past step 109
AGENTS_LIFETIME_NS = STEP_NS + STEP_NS // 2  # a frame's cubes vanish when no frame follows
SCENARIO_METADATA = "fmae.scenario"
BATCH_SCENARIOS = 64  # scenarios read per SQL round trip
SHOWN_MISSING = 3


@dataclass(frozen=True)
class ExportConfig:
    """What `fmae export mcap` writes: the scenarios (ids, or a split narrowed to a city), the runs."""

    db: Database
    out: Path
    scenario_ids: tuple[str, ...] = ()
    split: str | None = None
    city: str | None = None
    runs: tuple[str, ...] = ()
    log_id: str | None = None
    scene: bool = True
    objects_topic: str = OBJECTS_TOPIC
    map_topic: str = MAP_TOPIC
    force: bool = False  # replace an `out` that is an existing DuckDB database
    source_timeline: bool = False  # a side-car on the source log's timeline (fmae_eval/exports/source_timeline.py)
    source_log: str | None = None  # with source_timeline: only the windows of this log

    def check(self) -> None:
        """Raises FmaeError unless exactly one of ids / split is given (or, for a side-car, a --log), a
        city only with a split, --log only with --source-timeline, `out` not a folder."""
        if self.source_log is not None and not self.source_timeline:
            raise FmaeError("--log chooses the drive log of a --source-timeline side-car; add --source-timeline")
        if self.log_id is not None and self.source_timeline:
            raise FmaeError("--log-id names a log of scenarios; a --source-timeline side-car is on the timeline of "
                            "the log its windows came from: leave --log-id out (--log chooses that log)")
        if self.scenario_ids and self.split is not None:
            raise FmaeError("give the scenarios to export: --scenario ID (repeatable) or --split S, not both")
        if not self.scenario_ids and self.split is None and self.source_log is None:
            raise FmaeError("give the scenarios to export: --scenario ID (repeatable) or --split S"
                            + (", or --log LOG for every window of one log" if self.source_timeline else ""))
        if self.city and self.scenario_ids:
            raise FmaeError("--city narrows --split; with --scenario, list the scenarios you want")
        if self.out.is_dir():
            raise FmaeError(f"--out {self.out}: is a folder; give a file path such as {self.out}/log.mcap")


@dataclass(frozen=True)
class Placement:
    """A scenario on the log's timeline: its step s is at ``start_ns + s * STEP_NS``."""

    scenario_id: str
    split: str
    city: str
    focal_track_id: str
    source: str
    source_uri: str
    num_timesteps: int
    own_start_timestamp_ns: int | None
    start_ns: int

    def time_ns(self, step: int) -> int:
        """Log time in ns of the scenario's step `step`."""
        return self.start_ns + step * STEP_NS


@dataclass
class ExportSummary:
    """What an export wrote: scenarios, frames, ground truths, forecasts per run, and the seconds it took."""
    out: Path
    city: str
    log_id: str
    scenarios: int = 0
    frames: int = 0
    ground_truth: int = 0
    forecasts: dict[str, int] = field(default_factory=dict)  # run -> scenarios with a forecast
    seconds: float = 0.0
    source_log: str | None = None  # a --source-timeline side-car: the log whose timeline it is on
    layout: Path | None = None  # the Foxglove layout written beside it (--layout)

    def missing_forecasts_note(self) -> str | None:
        """A one-line note naming the runs that lack a forecast for some exported scenarios, or None."""
        short = [f"{run} ({n} of {self.scenarios})" for run, n in self.forecasts.items() if n < self.scenarios]
        if not short:
            return None
        return "note: scenarios without a forecast are drawn without one: " + ", ".join(short[:SHOWN_MISSING]) + (
            f" and {len(short) - SHOWN_MISSING} more runs" if len(short) > SHOWN_MISSING else "")



def slot_num_timesteps(num_timesteps: int) -> int:
    """Steps a scenario takes on the timeline: its own plus the gap, up to a multiple of the stride."""
    return math.ceil((num_timesteps + GAP_NUM_TIMESTEPS) / SLOT_ALIGN_NUM_TIMESTEPS) * SLOT_ALIGN_NUM_TIMESTEPS


def plan_timeline(rows: list[tuple]) -> list[Placement]:
    """Placements of scenarios rows (id, split, city, focal, source, uri, num_timesteps, start_ns), in order."""
    placements, offset = [], 0
    origin = rows[0][7] if rows and rows[0][7] is not None and rows[0][7] >= 0 else 0
    for sid, split, city, focal, source, uri, steps, own_start in rows:
        placements.append(Placement(sid, split, city, focal, source, uri, steps, own_start, origin + offset * STEP_NS))
        offset += slot_num_timesteps(steps)
    return placements


def default_log_id(scenario_ids: list[str]) -> str:
    """The scenario id for one scenario, else "fmae-export-" and 16 hex digits of a hash of the ids."""
    if len(scenario_ids) == 1:
        return scenario_ids[0]
    return "fmae-export-" + hashlib.sha256("\n".join(scenario_ids).encode()).hexdigest()[:16]


_SCENARIO_COLUMNS = "scenario_id, split, city, focal_track_id, source, source_uri, num_timesteps, start_timestamp_ns"


def choose_scenarios(con: duckdb.DuckDBPyConnection, config: ExportConfig, chosen: list[str] | None) -> list[Placement]:
    """The scenarios to export on their timeline (`chosen`: the ids a --split selected); FmaeError for
    unknown ids or several cities."""
    if config.scenario_ids:
        ids = list(dict.fromkeys(config.scenario_ids))
        rows = con.execute(f"select {_SCENARIO_COLUMNS} from scenarios where list_contains($ids, scenario_id)",
                           {"ids": ids}).fetchall()
        found = {r[0]: r for r in rows}
        missing = [i for i in ids if i not in found]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise FmaeError(f"{config.db}: no scenario {missing[0]}{more}; list them with "
                            f"`fmae sql \"select scenario_id, split, city from scenarios\" --db {config.db}`")
        rows = [found[i] for i in ids]
    else:
        rows = con.execute(f"select {_SCENARIO_COLUMNS} from scenarios where list_contains($ids, scenario_id) "
                           "order by start_timestamp_ns nulls last, scenario_id", {"ids": chosen}).fetchall()
    cities: dict[str, int] = {}
    for row in rows:
        cities[row[2]] = cities.get(row[2], 0) + 1
    if len(cities) > 1:
        listed = ", ".join(f"{c} ({n})" for c, n in sorted(cities.items()))
        hint = "add --city C" if config.split is not None else "export each city's scenarios to its own file"
        raise FmaeError(f"the scenarios are in {len(cities)} cities: {listed}; a log is in one city (its fmae "
                        f"metadata names one, and `fmae ingest mcap` gives it to every window): {hint}")
    return plan_timeline(rows)


class _Scenario(Protocol):
    """What an export writes one after another: a scenario (a Placement, a side-car's window)."""

    @property
    def scenario_id(self) -> str:
        """The scenario's id."""


ScenarioT = TypeVar("ScenarioT", bound=_Scenario)


@dataclass(frozen=True)
class ScenarioRows:
    """What a batch of scenarios is drawn from: their tracks, lanes, the runs' forecasts and the ground truth."""

    tracks: Tracks
    lanes: dict[str, list[dict]]  # scenario -> its lane segments
    forecasts: dict[tuple[str, str], list[foxglove.Forecast]]  # (run, scenario) -> its forecasts
    truth: dict[str, list[tuple[str, np.ndarray, np.ndarray]]]  # scenario -> (track, x, y) of each ground truth

    @classmethod
    def read(cls, con: duckdb.DuckDBPyConnection, ids: list[str], runs: Sequence[str],
             tasks: dict[str, Task]) -> ScenarioRows:
        """The rows of scenarios `ids`: each run's forecasts from its task's table, the ground truth of the runs' tasks."""
        return cls(Tracks.read(con, ids), read_lanes(con, ids), read_forecasts(con, ids, runs_by_table(runs, tasks)),
                   read_ground_truth(con, ids, truth_views(runs, tasks)))


def read_batches(con: duckdb.DuckDBPyConnection, scenarios: Sequence[ScenarioT], runs: Sequence[str],
                 tasks: dict[str, Task]) -> Iterator[tuple[Sequence[ScenarioT], ScenarioRows]]:
    """The scenarios in batches of BATCH_SCENARIOS (one SQL round trip each), in order, with their rows."""
    for start in range(0, len(scenarios), BATCH_SCENARIOS):
        batch = scenarios[start : start + BATCH_SCENARIOS]
        yield batch, ScenarioRows.read(con, [s.scenario_id for s in batch], runs, tasks)



class ChannelWriter(Protocol):
    """What the Foxglove channels are written through: a ProfileWriter, or the side-car's writer."""

    def add_channel(self, topic: str, schema_name: str, schema_encoding: str, schema: bytes,
                    message_encoding: str) -> int:
        """A channel of `topic` with its schema; returns its id."""

    def write(self, channel: int, log_time_ns: int, data: bytes) -> None:
        """Writes `data` on `channel` at `log_time_ns`."""


class SceneChannels:
    """The Foxglove channels of one log and the messages written on them."""

    def __init__(self, log: ChannelWriter, runs: list[str], scene: bool) -> None:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import (
            FrameTransform,  # lazy: the protobuf classes load only when a log is written
        )
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import (
            SceneUpdate,  # lazy: the protobuf classes load only when a log is written
        )

        def channel(topic: str, message: type) -> int:
            return log.add_channel(topic, foxglove.schema_name(message), foxglove.SCHEMA_ENCODING,
                                   foxglove.file_descriptor_set(message), foxglove.MESSAGE_ENCODING)

        self.log = log
        self.scene = scene
        self.runs = {run: channel(foxglove.FORECASTS_TOPIC_PREFIX + run, SceneUpdate) for run in runs}
        if scene:
            self.lanes = channel(foxglove.LANES_TOPIC, SceneUpdate)
            self.agents = channel(foxglove.AGENTS_TOPIC, SceneUpdate)
            self.transform = channel(foxglove.TRANSFORM_TOPIC, FrameTransform)
        if scene or runs:
            self.truth = channel(foxglove.GROUND_TRUTH_TOPIC, SceneUpdate)

    def write(self, channel: int, log_time_ns: int, message) -> None:
        """Writes the protobuf `message` on `channel` at `log_time_ns`."""
        self.log.write(channel, log_time_ns, message.SerializeToString())


def write_lanes(scene: SceneChannels, scenario_id: str, lanes: list[dict], log_time_ns: int) -> None:
    """With the scene: the scenario's lanes (boundaries and centerlines) at `log_time_ns`."""
    if not scene.scene:
        return
    boundaries = [(np.asarray(r[f"{side}_boundary_x"]), np.asarray(r[f"{side}_boundary_y"]))
                  for r in lanes for side in ("left", "right")]
    centerlines = [(np.asarray(r["centerline_x"]), np.asarray(r["centerline_y"])) for r in lanes]
    scene.write(scene.lanes, log_time_ns, foxglove.lanes_update(scenario_id, boundaries, centerlines, log_time_ns))


def focal_index(cols: dict[str, list], focal_track_id: str) -> int | None:
    """The focal track's place in a frame's columns, or None when the frame does not hold it."""
    return cols["track_id"].index(focal_track_id) if focal_track_id in cols["track_id"] else None


def write_agents(scene: SceneChannels, scenario_id: str, focal_track_id: str, cols: dict[str, list], t: int) -> None:
    """One frame of the scene at log time `t`: every object as a cube, and the focal frame where the frame
    holds the focal track."""
    scene.write(scene.agents, t, foxglove.agents_update(
        scenario_id, cols["track_id"], cols["object_type"], cols["object_category"], cols["position_x"],
        cols["position_y"], cols["heading"], t, AGENTS_LIFETIME_NS))
    i = focal_index(cols, focal_track_id)
    if i is not None:
        scene.write(scene.transform, t, foxglove.focal_transform(
            cols["position_x"][i], cols["position_y"][i], cols["heading"][i], t))


def _write_scenario(log: ProfileWriter, scene: SceneChannels, p: Placement, rows: ScenarioRows,
                    summary: ExportSummary, tasks: dict[str, Task]) -> None:
    start = p.time_ns(0)
    log.writer.add_metadata(SCENARIO_METADATA, {
        "scenario_id": p.scenario_id, "split": p.split, "city": p.city, "focal_track_id": p.focal_track_id,
        "source": p.source, "source_uri": p.source_uri, "num_timesteps": str(p.num_timesteps),
        "start_timestamp_ns": "" if p.own_start_timestamp_ns is None else str(p.own_start_timestamp_ns),
        "log_time_ns": str(start)})
    lanes = rows.lanes.get(p.scenario_id, [])
    log.write_map([lane_segment(row) for row in lanes], log_time_ns=start)
    write_lanes(scene, p.scenario_id, lanes, start)
    for step, cols in rows.tracks.frames(p.scenario_id, p.num_timesteps):
        t = p.time_ns(step)
        log.write_frame(Frame(timestamp_ns=t, track_id=cols["track_id"], object_type=cols["object_type"],
                              position_x=cols["position_x"], position_y=cols["position_y"], heading=cols["heading"],
                              velocity_x=cols["velocity_x"], velocity_y=cols["velocity_y"],
                              object_category=cols["object_category"]))
        summary.frames += 1
        if scene.scene:
            write_agents(scene, p.scenario_id, p.focal_track_id, cols, t)
        if step == AV2_CURRENT_TIMESTEP_INDEX:
            write_forecasts(scene, p.scenario_id, t, rows.forecasts, rows.truth, summary, tasks)


def write_forecasts(scene: SceneChannels, scenario_id: str, t: int, forecasts: dict, truth: dict, summary: ExportSummary,
                    tasks: dict[str, Task]) -> None:
    """The scenario's ground truth and each run's forecast at log time `t` (its current step), each
    run drawn as its task forecasts (`Task.joint`: worlds across the actors, else modes per track)."""
    if scenario_id in truth and (scene.scene or scene.runs):
        scene.write(scene.truth, t, foxglove.ground_truth_update(scenario_id, truth[scenario_id], t,
                                                                 FORECAST_LIFETIME_NS))
        summary.ground_truth += 1
    for index, (run, channel) in enumerate(scene.runs.items()):
        modes = forecasts.get((run, scenario_id))
        if modes:
            draw = foxglove.worlds_update if tasks[run].joint else foxglove.forecast_update
            scene.write(channel, t, draw(run, index, scenario_id, modes, t, FORECAST_LIFETIME_NS))
            summary.forecasts[run] += 1


@dataclass(frozen=True)
class ExportPlan:
    """A checked export: the scenarios on their timeline, the runs, the log's city and id."""

    config: ExportConfig
    placements: tuple[Placement, ...]
    runs: tuple[str, ...]
    city: str
    log_id: str
    tasks: dict[str, Task] = field(default_factory=dict)  # run -> its task


def runs_by_table(runs: Sequence[str], tasks: dict[str, Task]) -> dict[str, list[str]]:
    """The runs of each predictions table (`Task.predictions_table`), in the runs' order."""
    tables: dict[str, list[str]] = {}
    for run in runs:
        tables.setdefault(tasks[run].predictions_table, []).append(run)
    return tables


def truth_views(runs: Sequence[str], tasks: dict[str, Task]) -> tuple[str, ...]:
    """The ground-truth views (`Task.ground_truth`) of the runs' tasks; the single-agent (focal) one without runs."""
    views = tuple(dict.fromkeys(tasks[run].ground_truth for run in runs))
    return views or (TASKS[SINGLE_AGENT].ground_truth,)


def run_tasks(con: duckdb.DuckDBPyConnection, runs: Sequence[str]) -> dict[str, Task]:
    """The task of each of `runs`; FmaeError (check_runs') naming the known runs for an unknown one."""
    known = dict(con.execute("select run, coalesce(task, ?) from runs where list_contains(?, run)",
                             [SINGLE_AGENT, list(runs)]).fetchall())
    if len(known) < len(set(runs)):
        check_runs(con, list(runs))  # raises: no run named ...
    for task in dict.fromkeys(known.values()):
        check_runs(con, [r for r in runs if known[r] == task], task)
    return {run: TASKS[known[run]] for run in runs}


def check_export(config: ExportConfig) -> tuple[tuple[str, ...], list[str] | None]:
    """Checks the options and the output path; returns the runs (each once, in order) and the ids of the
    scenarios a --split chose (None when they are given by id, or a side-car's --log alone chooses them)."""
    config.check()
    config.db.require()
    config.db.refuse_as_output(config.out, force=config.force)
    runs = tuple(dict.fromkeys(config.runs))
    chosen = None if config.scenario_ids or config.split is None else select_scenario_ids(
        config.db, ScenarioSelection(split=config.split, cities=(config.city,) if config.city else ()))
    return runs, chosen


def plan_export(config: ExportConfig) -> ExportPlan:
    """Checks everything (options, output path, scenarios, cities, runs) before anything is written."""
    runs, chosen = check_export(config)
    with config.db.reader() as con:
        placements = choose_scenarios(con, config, chosen)
        tasks = run_tasks(con, runs)
    ids = [p.scenario_id for p in placements]
    return ExportPlan(config, tuple(placements), runs, placements[0].city, config.log_id or default_log_id(ids), tasks)


def write_export(plan: ExportPlan, on_progress: Callable[[int], None] | None = None) -> ExportSummary:
    """Writes the planned log to its --out atomically (a reader sees the old file or the whole new one)."""
    began = time.perf_counter()
    config = plan.config
    summary = ExportSummary(config.out, plan.city, plan.log_id, forecasts={run: 0 for run in plan.runs})

    def write(con: duckdb.DuckDBPyConnection, tmp: str) -> None:
        with open(tmp, "wb") as stream:
            log = ProfileWriter(stream, city=plan.city, log_id=plan.log_id, objects_topic=config.objects_topic,
                                map_topic=config.map_topic)
            scene = SceneChannels(log, list(plan.runs), config.scene)
            previous_end: int | None = None
            for batch, rows in read_batches(con, plan.placements, plan.runs, plan.tasks):
                for p in batch:
                    if previous_end is not None:
                        _write_gap(log, previous_end, p.start_ns)
                    _write_scenario(log, scene, p, rows, summary, plan.tasks)
                    previous_end = p.time_ns(p.num_timesteps)
                    summary.scenarios += 1
                    if on_progress:
                        on_progress(1)
            log.finish()

    with config.db.reader() as con:
        atomic_write(config.out, lambda tmp: write(con, tmp))
    summary.seconds = time.perf_counter() - began
    return summary


def export_mcap(config: ExportConfig, on_progress: Callable[[int], None] | None = None) -> ExportSummary:
    """`plan_export` then `write_export`: the selected scenarios (and runs) as one log; see the module docstring."""
    return write_export(plan_export(config), on_progress)


def _write_gap(log: ProfileWriter, from_ns: int, to_ns: int) -> None:
    """Frames without objects from `from_ns` up to (not including) `to_ns`, so the topic stays at 10 Hz."""
    for t in range(from_ns, to_ns, STEP_NS):
        log.write_frame(Frame(timestamp_ns=t, track_id=[], object_type=[], position_x=[], position_y=[],
                              heading=[], velocity_x=[], velocity_y=[], object_category=[]))

