"""A copy of an AV2 scenario edited so every selection rule has cases on both sides of it.

Tracks are moved (each whole track by one offset) so that at the current step some lie just
inside and just outside the 150 m radius, and some lie inside it but far from every lane (the
5 m rule drops them). Lane segments are added to the map: far away, crossing the L-infinity
box with both waypoints outside it, a spike whose only inside waypoint the 50-point resampling
misses, one whose boundaries start with a repeated waypoint (av2's resampling gives NaN, so it is
never selected), and one leaving the local 150 m box half way.
"""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

NOW = 49
LANE_WIDTH_M = 3.5
FIRST_NEW_LANE_ID = 990_000_000


def _boundary(points: list[tuple[float, float]], side: float, direction: np.ndarray) -> list[dict]:
    normal = np.array([-direction[1], direction[0]]) * side * LANE_WIDTH_M / 2
    return [{"x": float(x + normal[0]), "y": float(y + normal[1]), "z": 0.0} for x, y in points]


def _lane(lane_id: int, points: list[tuple[float, float]], repeat_first: bool = False) -> dict:
    ends = np.array(points[-1]) - np.array(points[0])
    direction = ends / np.linalg.norm(ends)
    left, right = _boundary(points, 1.0, direction), _boundary(points, -1.0, direction)
    if repeat_first:
        left.insert(0, dict(left[0]))
        right.insert(0, dict(right[0]))
    return {
        "id": lane_id, "is_intersection": False, "lane_type": "VEHICLE",
        "left_lane_boundary": left, "right_lane_boundary": right,
        "left_lane_mark_type": "NONE", "right_lane_mark_type": "NONE",
        "left_neighbor_id": None, "right_neighbor_id": None, "predecessors": [], "successors": [],
    }


def stress_lanes(origin: np.ndarray) -> list[dict]:
    ox, oy = origin
    return [
        _lane(FIRST_NEW_LANE_ID, [(ox + 400, oy + 400), (ox + 420, oy + 400)]),  # far: never selected
        _lane(FIRST_NEW_LANE_ID + 1, [(ox - 300, oy + 100), (ox + 300, oy + 100)]),  # crosses the box
        # a spike whose tip waypoint is inside, but the resampled points next to it are not
        _lane(FIRST_NEW_LANE_ID + 2, [(ox - 2000, oy + 600), (ox, oy + 149.5), (ox + 2000, oy + 600)]),
        _lane(FIRST_NEW_LANE_ID + 3, [(ox + 10, oy + 10), (ox + 30, oy + 12)], repeat_first=True),
        _lane(FIRST_NEW_LANE_ID + 4, [(ox + 100, oy - 100), (ox + 250, oy - 140)]),  # leaves the box
    ]


RADIUS_TARGETS: list[tuple[float, float]] = [(149.0, 0.0), (0.0, -149.9), (150.2, 0.0), (-106.2, 106.2), (0.0, 151.0)]
"""Where tracks are moved to at the current step, relative to the origin (world axes)."""


def write_stress_scenario(source_dir: Path, out_root: Path,
                          off_lane_targets: list[tuple[float, float]]) -> tuple[Path, dict[str, tuple[float, float]]]:
    """Writes the edited copy of `source_dir` under out_root/<id>/; returns that folder and
    the moved tracks with their targets.

    off_lane_targets: local-ish (world-axis) offsets from the origin, each >20 m from every lane,
    where tracks are moved to (so they are candidates that the 5 m rule drops).
    """
    scenario_id = source_dir.name
    out = out_root / scenario_id
    out.mkdir(parents=True)
    table = pq.read_table(source_dir / f"scenario_{scenario_id}.parquet")
    focal = table.column("focal_track_id")[0].as_py()
    track = table.column("track_id").to_numpy(zero_copy_only=False)
    step = table.column("timestep").to_numpy()
    x = table.column("position_x").to_numpy().copy()
    y = table.column("position_y").to_numpy().copy()
    at_now = step == NOW
    origin = np.array([x[at_now & (track == focal)][0], y[at_now & (track == focal)][0]])

    targets = RADIUS_TARGETS + list(off_lane_targets)
    movable = [t for t in dict.fromkeys(track[at_now]) if t != focal]
    moved = dict(zip(movable, targets))
    for track_id, target in moved.items():
        rows = track == track_id
        now_row = rows & at_now
        offset = origin + np.array(target) - np.array([x[now_row][0], y[now_row][0]])
        x[rows] += offset[0]
        y[rows] += offset[1]
    table = table.set_column(table.schema.get_field_index("position_x"), "position_x", pa.array(x))
    table = table.set_column(table.schema.get_field_index("position_y"), "position_y", pa.array(y))
    pq.write_table(table, out / f"scenario_{scenario_id}.parquet")

    map_name = f"log_map_archive_{scenario_id}.json"
    static_map = msgspec.json.decode((source_dir / map_name).read_bytes())
    for lane in stress_lanes(origin):
        static_map["lane_segments"][str(lane["id"])] = lane
    (out / map_name).write_bytes(msgspec.json.encode(static_map))
    return out, moved


def off_lane_points(source_dir: Path, min_distance_m: float = 20.0, count: int = 3) -> list[tuple[float, float]]:
    """Offsets from the focal origin, within 140 m, at least min_distance_m from every lane centerline
    point and waypoint of the original map and of the added lanes."""
    scenario_id = source_dir.name
    table = pq.read_table(source_dir / f"scenario_{scenario_id}.parquet")
    is_focal = pc.equal(table.column("track_id"), table.column("focal_track_id"))
    now = pc.and_(pc.equal(table.column("timestep"), NOW), is_focal)
    focal_now = table.filter(now)
    origin = np.array([focal_now.column("position_x")[0].as_py(), focal_now.column("position_y")[0].as_py()])
    static_map = msgspec.json.decode((source_dir / f"log_map_archive_{scenario_id}.json").read_bytes())
    lanes = list(static_map["lane_segments"].values()) + stress_lanes(origin)
    dense = []  # every boundary segment sampled at 100 points, so long straight ones count too
    for lane in lanes:
        for side in ("left_lane_boundary", "right_lane_boundary"):
            b = np.array([(p["x"], p["y"]) for p in lane[side]])
            for a, c in zip(b[:-1], b[1:]):
                dense.append(a + np.linspace(0, 1, 100)[:, None] * (c - a))
    points = np.concatenate(dense) - origin
    found = []
    for r in (60.0, 90.0, 120.0, 140.0):
        for angle in np.linspace(0, 2 * np.pi, 72, endpoint=False):
            p = np.array([r * np.cos(angle), r * np.sin(angle)])
            if np.linalg.norm(points - p, axis=1).min() >= min_distance_m:
                found.append((float(p[0]), float(p[1])))
                if len(found) == count:
                    return found
    return found

