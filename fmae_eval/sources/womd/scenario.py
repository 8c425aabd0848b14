"""One WOMD `Scenario` proto as the raw tables' rows (fmae_eval/ingest/tables.py): its tracks as
object_states, its lane centres as lane_segments; BadInput naming the first problem otherwise.

- Tracks: one row per valid state (a state with valid=false is a step the track was not seen,
  so it has no row, as in AV2); timestep = the state's index, observed = up to the current step
  (current_time_index). Track ids are the proto's ids as text; the SDC track (sdc_track_index) is
  the ego, track "AV" as in AV2 and the drive logs. Object types: vehicle, pedestrian, cyclist, and
  unknown for TYPE_UNSET and TYPE_OTHER.
- Categories: tracks_to_predict are scored (2), the first of them the focal track (3): WOMD names
  no single focal agent, and the single-agent views need one; every other track is unscored (1).
- Lanes: each lane centre of at least 2 points is a lane segment with its id, entry lanes as
  predecessors, exit lanes as successors, its first left and right neighbours, is_intersection
  from `interpolating`, lane_type BIKE for a bike lane and VEHICLE otherwise. Its boundaries are
  the road lines or edges its boundary segments name: one segment over the whole lane gives that
  feature's polyline as it is; otherwise each centre point a segment covers takes the nearest
  point of the segment's feature, and a point none covers (WOMD leaves intersection lanes without
  boundaries) lies DEFAULT_LANE_WIDTH_M / 2 beside the centre. Mark types come from the road line's
  type (a road edge is NONE); a side without boundary segments has none. Road lines, road edges,
  crosswalks and stop signs are not kept as rows of their own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from fmae_eval.ingest.lanes import LaneFields, ParsedMap
from fmae_eval.ingest.logs.windows import DEFAULT_EGO_TRACK_ID
from fmae_eval.ingest.steps import StepLayout
from fmae_eval.ingest.tables import BadInput, TrackRows

DEFAULT_LANE_WIDTH_M = 3.6  # a lane side without a boundary lies half of this beside the centre
OBJECT_TYPES: dict[int, str] = {0: "unknown", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "unknown"}
BIKE_LANE = 3  # LaneCenter.LaneType TYPE_BIKE_LANE
ROAD_LINE_MARKS: dict[int, str] = {  # RoadLine.RoadLineType -> AV2's lane mark type
    0: "UNKNOWN", 1: "DASHED_WHITE", 2: "SOLID_WHITE", 3: "DOUBLE_SOLID_WHITE", 4: "DASHED_YELLOW",
    5: "DOUBLE_DASH_YELLOW", 6: "SOLID_YELLOW", 7: "DOUBLE_SOLID_YELLOW", 8: "SOLID_DASH_YELLOW",
}
ROAD_EDGE_MARK = "NONE"
SCORED, FOCAL, UNSCORED = 2, 3, 1


@dataclass(frozen=True)
class WomdPart:
    """One scenario read from a record: its scenarios row (num_lane_segments still to come), rows, map."""

    scenario: dict
    tracks: TrackRows
    map: ParsedMap


def _track_rows(proto: Any, ids: list[str]) -> tuple[TrackRows, str, int, int]:
    """The valid states of every track as TrackRows, the focal track's id, the timesteps with a valid
    state and the tracks with one."""
    n_steps = len(proto.timestamps_seconds)
    predicted = [r.track_index for r in proto.tracks_to_predict]
    for index in predicted:
        if not 0 <= index < len(proto.tracks):
            raise BadInput("validate", f"tracks_to_predict names track index {index} of {len(proto.tracks)} tracks")
    if not predicted:
        raise BadInput("validate", "no tracks_to_predict: fmae needs one to be the focal track")
    category = np.full(len(proto.tracks), UNSCORED, dtype=np.int8)
    category[predicted] = SCORED
    category[predicted[0]] = FOCAL
    values = []  # per state: x, y, heading, velocity x and y, valid; one pass over the states
    for t, track in enumerate(proto.tracks):
        states = track.states
        if len(states) != n_steps:
            raise BadInput("validate", f"track {ids[t]} has {len(states)} states for {n_steps} timestamps")
        values.extend([(s.center_x, s.center_y, s.heading, s.velocity_x, s.velocity_y, s.valid) for s in states])
    table = np.array(values, dtype=np.float64).reshape(len(proto.tracks), n_steps, 6)
    valid = table[:, :, 5] != 0
    track_code, timestep = np.nonzero(valid)  # track-major, then by step: each track's rows in order
    if not len(track_code):
        raise BadInput("validate", "no valid object states")
    focal = predicted[0]
    if not valid[focal, proto.current_time_index]:
        raise BadInput("validate", f"focal track {ids[focal]} (the first of tracks_to_predict) has no valid state at "
                       f"the current step {proto.current_time_index}")
    floats = tuple(np.ascontiguousarray(table[:, :, c][valid]) for c in range(5))  # FLOAT_COLUMNS' order
    types = [OBJECT_TYPES.get(track.object_type, "unknown") for track in proto.tracks]
    type_names = sorted(set(types))
    type_codes = np.array([type_names.index(name) for name in types], dtype=np.int32)[track_code]
    rows = TrackRows(
        track_codes=track_code.astype(np.int32),
        track_names=pa.array(ids, pa.string()),
        type_codes=type_codes,
        type_names=pa.array(type_names, pa.string()),
        timestep=timestep.astype(np.int16),
        observed=timestep <= proto.current_time_index,
        category=category[track_code],
        floats=floats,
    )
    return rows, ids[focal], int(np.count_nonzero(valid.any(axis=0))), int(np.count_nonzero(valid.any(axis=1)))


def _track_ids(proto: Any) -> list[str]:
    """Each track's id as text, the SDC's "AV"; BadInput on a repeated id or a bad SDC index."""
    if not 0 <= proto.sdc_track_index < len(proto.tracks):
        raise BadInput("validate", f"sdc_track_index {proto.sdc_track_index} is not one of the "
                       f"{len(proto.tracks)} tracks")
    ids = [str(track.id) for track in proto.tracks]
    ids[proto.sdc_track_index] = DEFAULT_EGO_TRACK_ID
    if len(set(ids)) != len(ids):
        seen: set[str] = set()
        repeated = next(i for i in ids if i in seen or seen.add(i))  # type: ignore[func-returns-value]
        raise BadInput("validate", f"track id {repeated} is given to two tracks")
    return ids


def _polylines(proto: Any) -> tuple[np.ndarray, dict[int, tuple[int, int, str]], list[tuple[Any, Any, int, int]]]:
    """Every lane centre's and boundary line's points in one (n, 3) array, read in one pass: the
    road lines and edges by id (their first point, count and mark type) and the lane centres
    (feature, lane, first point, count), in the map's order."""
    coords: list[tuple[float, float, float]] = []
    lines: dict[int, tuple[int, int, str]] = {}
    lanes: list[tuple[Any, Any, int, int]] = []
    for feature in proto.map_features:
        kind = feature.WhichOneof("feature_data")
        if kind == "lane":
            polyline = feature.lane.polyline
        elif kind == "road_line":
            polyline = feature.road_line.polyline
        elif kind == "road_edge":
            polyline = feature.road_edge.polyline
        else:
            continue
        first = len(coords)
        coords.extend([(p.x, p.y, p.z) for p in polyline])
        if kind == "lane":
            lanes.append((feature, feature.lane, first, len(coords) - first))
        else:
            mark = ROAD_EDGE_MARK if kind == "road_edge" else ROAD_LINE_MARKS.get(feature.road_line.type, "UNKNOWN")
            lines[feature.id] = (first, len(coords) - first, mark)
    return np.array(coords, dtype=np.float64).reshape(-1, 3), lines, lanes


def _left_normals(xyz: np.ndarray, lanes: list[tuple[Any, Any, int, int]]) -> np.ndarray:
    """(n, 3) unit normals to the left of every lane centre point (z 0): the tangent at a point is
    its chord, the mean of the two chords inside a lane; zero where the centre does not move."""
    normals = np.zeros_like(xyz)
    if not lanes:
        return normals
    first = np.array([lane[2] for lane in lanes])
    count = np.array([lane[3] for lane in lanes])
    is_lane = np.zeros(len(xyz) + 1, dtype=np.int64)
    np.add.at(is_lane, first, 1)
    np.add.at(is_lane, first + count, -1)
    on_lane = np.cumsum(is_lane)[:-1] > 0
    starts = np.zeros(len(xyz), dtype=bool)
    starts[first[count > 0]] = True
    ends = np.zeros(len(xyz), dtype=bool)
    ends[(first + count - 1)[count > 0]] = True
    chord = np.zeros((len(xyz), 2))
    chord[:-1] = np.diff(xyz[:, :2], axis=0)  # point i to i + 1
    before = np.zeros_like(chord)
    before[1:] = chord[:-1]  # point i - 1 to i
    has_before, has_after = ~starts, ~ends
    tangent = np.where((has_before & has_after)[:, None], (before + chord) / 2,
                       np.where(has_after[:, None], chord, before))
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    unit = np.divide(tangent, norm, out=np.zeros_like(tangent), where=norm > 0)
    normals[:, 0], normals[:, 1] = -unit[:, 1], unit[:, 0]
    normals[~on_lane] = 0
    return normals


def _side(xyz: np.ndarray, centre: np.ndarray, segments: Any, lines: dict[int, tuple[int, int, str]],
          default: np.ndarray) -> tuple[list[dict[str, float]], str | None]:
    """One boundary of a lane (waypoints) and its mark type, from its boundary segments."""
    n = len(centre)
    known = [(s.lane_start_index, s.lane_end_index, lines[s.boundary_feature_id]) for s in segments
             if s.boundary_feature_id in lines]
    mark = known[0][2][2] if known else None
    if len(known) == 1 and known[0][0] <= 0 and known[0][1] >= n - 1 and known[0][2][1]:
        first, count, _ = known[0][2]
        points = xyz[first:first + count]
    else:
        points = default.copy()
        for start, end, (first, count, _) in known:
            start, end = max(int(start), 0), min(int(end), n - 1)
            if end < start or not count:
                continue
            line = xyz[first:first + count]
            part = centre[start:end + 1, None, :2] - line[None, :, :2]
            points[start:end + 1] = line[np.argmin((part ** 2).sum(axis=2), axis=1)]
    return [{"x": x, "y": y, "z": z} for x, y, z in points.tolist()], mark


def _lanes(proto: Any) -> list[LaneFields]:
    """The lane centres as LaneFields (see the module's docstring)."""
    xyz, lines, lane_features = _polylines(proto)
    lane_features = [lane for lane in lane_features if lane[3] >= 2]
    offsets = _left_normals(xyz, lane_features) * (DEFAULT_LANE_WIDTH_M / 2)
    lanes = []
    for feature, lane, first, count in lane_features:
        centre = xyz[first:first + count]
        offset = offsets[first:first + count]
        left, left_mark = _side(xyz, centre, lane.left_boundaries, lines, centre + offset)
        right, right_mark = _side(xyz, centre, lane.right_boundaries, lines, centre - offset)
        lanes.append(LaneFields(
            id=feature.id,
            is_intersection=bool(lane.interpolating),
            lane_type="BIKE" if lane.type == BIKE_LANE else "VEHICLE",
            left_lane_boundary=left,
            right_lane_boundary=right,
            successors=list(lane.exit_lanes),
            predecessors=list(lane.entry_lanes),
            left_lane_mark_type=left_mark,
            right_lane_mark_type=right_mark,
            left_neighbor_id=lane.left_neighbors[0].feature_id if len(lane.left_neighbors) else None,
            right_neighbor_id=lane.right_neighbors[0].feature_id if len(lane.right_neighbors) else None,
        ))
    return lanes


def read_scenario(proto: Any, split: str, city: str, uri: str, source: str, steps: StepLayout) -> WomdPart:
    """A parsed Scenario's rows; BadInput ("validate") naming the first thing fmae cannot use."""
    if not proto.scenario_id:
        raise BadInput("validate", "no scenario_id")
    n_steps = len(proto.timestamps_seconds)
    if proto.current_time_index != steps.current:
        raise BadInput("validate", f"current_time_index {proto.current_time_index}: fmae reads WOMD scenarios with "
                       f"the current step at index {steps.current} ({steps.history} history steps)")
    if n_steps <= proto.current_time_index:
        raise BadInput("validate", f"{n_steps} timestamps, none at current_time_index {proto.current_time_index}")
    ids = _track_ids(proto)
    tracks, focal, num_timesteps, num_tracks = _track_rows(proto, ids)
    stamps = proto.timestamps_seconds
    scenario = {
        "scenario_id": proto.scenario_id,
        "split": split,
        "city": city,
        "focal_track_id": focal,
        "source": source,
        "source_uri": uri,
        "map_uri": uri,
        "num_timesteps": num_timesteps,
        "num_tracks": num_tracks,
        "start_timestamp_ns": round(stamps[0] * 1e9),
        "end_timestamp_ns": round(stamps[-1] * 1e9),
        "ego_source_id": str(proto.tracks[proto.sdc_track_index].id),  # the SDC's WOMD id (its track is AV)
    }
    return WomdPart(scenario, tracks, ParsedMap(f"scenario {proto.scenario_id}", _lanes(proto)))
