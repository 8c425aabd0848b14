"""Logs for the MCAP tests: AV2 scenarios written in the fmae profile, and plain-Writer logs."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from fmae_eval.mcap import profile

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
