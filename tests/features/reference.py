"""A straightforward reference implementation of docs/CONVENTIONS.md, for testing the extractor.

Reads the *source files* with the av2 API (never the database), loops over agents, states
and lanes one at a time, and computes in float64. It is written to be read against the
conventions line by line, not to be fast.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap

RADIUS_M = 150.0
NOW = 49  # index of the current step in the sorted distinct timesteps
STEPS = 110
HISTORY = 50
LANE_POINTS = 20
DROP_DISTANCE_M = 5.0
OBJECT_TYPES = ["vehicle", "pedestrian", "motorcyclist", "cyclist", "bus",
                "static", "background", "construction", "riderless_bicycle", "unknown"]
COMBINED = {"vehicle": 0, "bus": 0, "pedestrian": 1, "motorcyclist": 2, "cyclist": 2}
LANE_TYPES = ["VEHICLE", "BIKE", "BUS"]


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def reference_features(scenario_dir: Path) -> dict:
    """The model inputs of one AV2 scenario folder, as numpy arrays (float64 / bool / int)."""
    scenario_id = scenario_dir.name
    parquet = scenario_dir / f"scenario_{scenario_id}.parquet"
    scenario = load_argoverse_scenario_parquet(parquet)
    static_map = ArgoverseStaticMap.from_json(scenario_dir / f"log_map_archive_{scenario_id}.json")
    file_rows = pd.read_parquet(parquet, columns=["track_id", "timestep"])  # the rows in file order

    tracks = {track.track_id: track for track in scenario.tracks}
    timesteps = sorted({state.timestep for track in scenario.tracks for state in track.object_states})
    step_index = {timestep: i for i, timestep in enumerate(timesteps)}
    now = timesteps[NOW]

    def state_at(track, timestep):
        for state in track.object_states:
            if state.timestep == timestep:
                return state
        return None

    focal_id = scenario.focal_track_id
    focal_now = state_at(tracks[focal_id], now)
    origin = np.array(focal_now.position, dtype=np.float64)
    theta = float(focal_now.heading)
    rotation = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])

    def local(point) -> np.ndarray:
        return (np.asarray(point, dtype=np.float64)[:2] - origin) @ rotation

    # candidates: a row at the current step within the radius; focal first, then row order at step 49
    order = [focal_id]
    for track_id, timestep in zip(file_rows["track_id"], file_rows["timestep"]):
        if timestep != now or track_id == focal_id:
            continue
        distance = np.linalg.norm(np.array(state_at(tracks[track_id], now).position) - origin)
        if distance <= RADIUS_M:
            order.append(track_id)

    agents = []
    for track_id in order:
        track = tracks[track_id]
        padded = np.ones(STEPS, dtype=bool)
        positions = np.zeros((STEPS, 2))
        angles = np.zeros(STEPS)
        speeds = np.zeros(STEPS)
        for state in track.object_states:
            t = step_index[state.timestep]
            padded[t] = False
            positions[t] = local(state.position)
            angles[t] = wrap(state.heading - theta)
            speeds[t] = np.linalg.norm(state.velocity)
        type_name = track.object_type.value
        type_index = OBJECT_TYPES.index(type_name)
        if type_index >= 5 or padded[NOW]:
            padded[HISTORY:] = True
        x = np.zeros((HISTORY, 2))
        velocity_diff = np.zeros(HISTORY)
        for t in range(1, HISTORY):
            if not padded[t] and not padded[t - 1]:
                x[t] = positions[t] - positions[t - 1]
                velocity_diff[t] = speeds[t] - speeds[t - 1]
        y = np.zeros((STEPS - HISTORY, 2))
        for t in range(HISTORY, STEPS):
            if not padded[t] and not padded[NOW]:
                y[t - HISTORY] = positions[t] - positions[NOW]
        agents.append({
            "track_id": track_id,
            "x": x, "y": y,
            "x_attr": [type_index, int(track.category.value), COMBINED.get(type_name, 3)],
            "x_positions": positions[:HISTORY], "x_centers": positions[NOW],
            "x_angles": angles, "x_velocity": speeds, "x_velocity_diff": velocity_diff,
            "x_padding_mask": padded,
        })

    lanes = []
    with np.errstate(invalid="ignore", divide="ignore"):  # av2 resamples degenerate boundaries to NaN
        nearby = static_map.get_nearby_lane_segments(origin, RADIUS_M)
    for segment in nearby:
        centerline, width = compute_midpoint_line(
            segment.left_lane_boundary.xyz, segment.right_lane_boundary.xyz, num_interp_pts=LANE_POINTS
        )
        points = np.array([local(p) for p in centerline])
        center = (points[9] + points[10]) / 2
        angle = math.atan2(points[10][1] - points[9][1], points[10][0] - points[9][0])
        padded = np.array([abs(p[0]) > RADIUS_M or abs(p[1]) > RADIUS_M for p in points])
        if padded.all():
            continue
        points[padded] = 0.0
        lanes.append({
            "lane_positions": points, "lane_centers": center, "lane_angles": angle,
            "lane_attr": [LANE_TYPES.index(segment.lane_type.value), width, float(segment.is_intersection)],
            "lane_padding_mask": padded,
        })

    lane_points = [p for lane in lanes for p in lane["lane_positions"]]
    kept = []
    for i, agent in enumerate(agents):
        if i == 0 or any(np.linalg.norm(agent["x_centers"] - p) < DROP_DISTANCE_M for p in lane_points):
            kept.append(agent)

    out = {key: np.array([a[key] for a in kept]) for key in kept[0] if key != "track_id"}
    for key in ("lane_positions", "lane_centers", "lane_angles", "lane_attr", "lane_padding_mask"):
        out[key] = np.array([lane[key] for lane in lanes])
    out["track_ids"] = [a["track_id"] for a in kept]
    out["origin"] = origin
    out["theta"] = theta
    out["city"] = scenario.city_name
    out["scenario_id"] = scenario_id
    return out
