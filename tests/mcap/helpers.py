"""Logs for the MCAP tests: AV2 scenarios written in the fmae profile, and plain-Writer logs; databases
for the export tests, and reading a written log back with the mcap reader."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.predict.store import RunInfo, cv_predictions, store_run
from fmae_eval.sources.mcap import profile

STEP_NS = 100_000_000


def av2_lanes(map_path: Path) -> list[profile.LaneSegment]:
    """The lane segments of an AV2 map archive, in the file's order, as profile messages."""
    lanes = json.loads(map_path.read_text())["lane_segments"].values()

    def points(boundary: list[dict]) -> list[profile.Point]:
        return [profile.Point(p["x"], p["y"], p["z"]) for p in boundary]

    return [profile.LaneSegment(
        id=lane["id"], is_intersection=lane["is_intersection"], lane_type=lane["lane_type"],
        left_lane_boundary=points(lane["left_lane_boundary"]), right_lane_boundary=points(lane["right_lane_boundary"]),
        successors=lane["successors"], predecessors=lane["predecessors"],
        left_lane_mark_type=lane.get("left_lane_mark_type"), right_lane_mark_type=lane.get("right_lane_mark_type"),
        left_neighbor_id=lane.get("left_neighbor_id"), right_neighbor_id=lane.get("right_neighbor_id"),
    ) for lane in lanes]


def av2_frames(parquet: Path, with_categories: bool = True) -> tuple[list[profile.Frame], dict]:
    """An AV2 scenario's rows as one frame per timestep (objects in the file's row order), at 10 Hz
    from its start timestamp; and facts of the scenario (city, focal track, start)."""
    table = pq.read_table(parquet).to_pylist()
    start = int(table[0]["start_timestamp"])
    frames: dict[int, profile.Frame] = {}
    for row in table:
        step = row["timestep"]
        frame = frames.setdefault(step, profile.Frame(start + step * STEP_NS, [], [], [], [], [], [], [],
                                                      [] if with_categories else None))
        frame.track_id.append(row["track_id"])
        frame.object_type.append(row["object_type"])
        for name in ("position_x", "position_y", "heading", "velocity_x", "velocity_y"):
            getattr(frame, name).append(row[name])
        if with_categories:
            frame.object_category.append(row["object_category"])
    facts = {"city": table[0]["city"], "focal": table[0]["focal_track_id"], "start_ns": start,
             "scenario_id": table[0]["scenario_id"]}
    return [frames[k] for k in sorted(frames)], facts


def write_av2_log(scenario_dir: Path, out: Path, log_id: str | None = None, with_categories: bool = True) -> dict:
    """The AV2 scenario in `scenario_dir` as a log in the profile (ProfileWriter): its lanes as the
    map at the first frame's time, its rows as frames. Returns the scenario's facts."""
    parquet = next(scenario_dir.glob("scenario_*.parquet"))
    map_path = next(scenario_dir.glob("log_map_archive_*.json"))
    frames, facts = av2_frames(parquet, with_categories)
    with open(out, "wb") as stream:
        log = profile.ProfileWriter(stream, city=facts["city"], log_id=log_id or facts["scenario_id"])
        log.write_map(av2_lanes(map_path), log_time_ns=frames[0].timestamp_ns)
        for frame in frames:
            log.write_frame(frame)
        log.finish()
    return facts


# -- a small scene for the bad-input tests ------------------------------------------------------

ROAD_SEGMENT_M = 20.0
ROAD_LENGTH_M = 600.0


def road_lanes() -> list[profile.LaneSegment]:
    """A straight two-lane road along +x, ROAD_LENGTH_M long, in ROAD_SEGMENT_M segments."""
    lanes = []
    num = int(ROAD_LENGTH_M / ROAD_SEGMENT_M)
    for lane, (y_right, y_left) in enumerate(((-3.5, 0.0), (0.0, 3.5))):
        for j in range(num):
            x0, x1 = j * ROAD_SEGMENT_M - 100.0, (j + 1) * ROAD_SEGMENT_M - 100.0
            lane_id = 1000 * (lane + 1) + j
            lanes.append(profile.LaneSegment(
                id=lane_id, is_intersection=False, lane_type="VEHICLE",
                left_lane_boundary=[profile.Point(x0, y_left, 0.0), profile.Point(x1, y_left, 0.0)],
                right_lane_boundary=[profile.Point(x0, y_right, 0.0), profile.Point(x1, y_right, 0.0)],
                successors=[lane_id + 1] if j + 1 < num else [], predecessors=[lane_id - 1] if j else [],
                left_neighbor_id=2000 + j if lane == 0 else None, right_neighbor_id=1000 + j if lane == 1 else None))
    return lanes


T0_NS = 1_650_000_000_000_000_000


def road_frames(num: int, t0_ns: int = T0_NS, step_ns: int = STEP_NS) -> list[profile.Frame]:
    """The AV and four vehicles driving along the road, and a parked car, one frame every step_ns."""
    frames = []
    speeds = {"AV": 8.0, "11": 9.0, "12": 7.0, "13": 10.0, "14": 6.0, "15": 0.0}
    start = {"AV": 0.0, "11": 15.0, "12": -20.0, "13": 40.0, "14": 60.0, "15": 30.0}
    lane_y = {"AV": -1.75, "11": -1.75, "12": 1.75, "13": 1.75, "14": -1.75, "15": -5.0}
    for k in range(num):
        t = k * step_ns / 1e9
        ids = list(speeds)
        frames.append(profile.Frame(
            timestamp_ns=t0_ns + k * step_ns, track_id=ids,
            object_type=["vehicle"] * len(ids),
            position_x=[start[i] + speeds[i] * t for i in ids], position_y=[lane_y[i] for i in ids],
            heading=[0.0] * len(ids), velocity_x=[speeds[i] for i in ids], velocity_y=[0.0] * len(ids)))
    return frames


def write_road_log(path: Path, frames: list[profile.Frame], with_map: bool = True, chunk_size: int = 16_384,
                   **options) -> Path:
    """The frames (and the road's map) through ProfileWriter, in small chunks."""
    with open(path, "wb") as stream:
        log = profile.ProfileWriter(stream, city="austin", log_id=path.stem, chunk_size=chunk_size, **options)
        if with_map:
            log.write_map(road_lanes(), log_time_ns=frames[0].timestamp_ns if frames else T0_NS)
        for frame in frames:
            log.write_frame(frame)
        log.finish()
    return path


# -- databases for the export tests, and logs read back ---------------------------------------

runner = CliRunner()
NUM_MODES = 6


def add_six_mode_run(db: Path, run: str = "six", seed: int = 0) -> None:
    """A run with 6 modes per scenario: the constant-velocity forecast bent sideways, random probabilities."""
    con = connect(db)
    try:
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
        cv = cv_predictions(con, ids).to_pylist()
        rng = np.random.default_rng(seed)
        rows = []
        for row in cv:
            p = rng.dirichlet(np.ones(NUM_MODES))
            for mode in range(NUM_MODES):
                bend = (mode - 2.5) * 0.2 * np.linspace(0.0, 1.0, 60) ** 2
                rows.append({"scenario_id": row["scenario_id"], "track_id": row["track_id"], "mode": mode,
                             "probability": float(p[mode]), "x": list(np.array(row["x"]) + bend),
                             "y": list(np.array(row["y"]) - bend)})
        store_run(con, RunInfo(run=run, kind="submission"), pa.Table.from_pylist(rows))
    finally:
        con.close()


def ingest(paths: list[Path], db: Path, split: str | None = None) -> Path:
    args = ["ingest", "av2", *map(str, paths), "--db", str(db)] + (["--split", split] if split else [])
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"])
    assert result.exit_code == 0, result.output
    add_six_mode_run(db)
    return db


@dataclass
class Log:
    """A log read back: per topic the (log time, schema name, encoding, data) of each message, in log-time order."""

    messages: dict[str, list[tuple[int, str, str, bytes]]] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    channels: dict[str, dict] = field(default_factory=dict)
    profile: str = ""

    def times(self, topic: str) -> list[int]:
        return [m[0] for m in self.messages.get(topic, [])]


def read_log(path: Path) -> Log:
    log = Log()
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        log.profile = reader.get_header().profile
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            log.channels[channel.topic] = {"schema": schema.name, "schema_encoding": schema.encoding,
                                           "message_encoding": channel.message_encoding,
                                           "metadata": dict(channel.metadata)}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            log.messages.setdefault(channel.topic, []).append((message.log_time, schema.name, schema.encoding,
                                                               message.data))
        log.metadata = [(record.name, dict(record.metadata)) for record in reader.iter_metadata()]
    return log
