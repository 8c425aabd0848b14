"""Lane graph shared by procedural and real maps, and lane-following routes for agents."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import cumulative_lengths, dedupe, total_turn, vertex_headings


@dataclass(eq=False)
class Lane:
    """One AV2 lane segment. Coordinates are in the map's local frame."""

    id: int
    center: np.ndarray  # (n, 2) dense centerline (~1 m spacing), direction of travel
    left: np.ndarray  # (m, 3) left boundary waypoints as written to the map file
    right: np.ndarray  # (k, 3) right boundary waypoints
    width: float
    lane_type: str = "VEHICLE"
    is_intersection: bool = False
    left_mark: str = "NONE"
    right_mark: str = "NONE"
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    turn: str = "straight"  # straight / left / right, from the heading change
    length: float = 0.0
    arc_length: np.ndarray | None = None  # (n,) along the centerline, from 0
    headings: np.ndarray | None = None  # (n,) unwrapped, at the centerline points
    first_point: tuple[float, float] = (0.0, 0.0)  # first / last centerline point, as floats
    last_point: tuple[float, float] = (0.0, 0.0)
    end_headings: tuple[float, float] = (0.0, 0.0)  # heading at the first / last point
    first_row: int = 0  # rows [first_row, end_row) of MapData.table hold this lane's (s, x, y, heading)
    end_row: int = 0


@dataclass(eq=False)
class MapData:
    """A scenario map: lanes plus drivable areas and pedestrian crossings (local frame)."""

    lanes: dict[int, Lane]
    areas: list[tuple[int, np.ndarray]]  # (id, (n, 3) polygon)
    crossings: list[tuple[int, np.ndarray, np.ndarray]]  # (id, edge1 (2, 3), edge2 (2, 3))
    layout: str
    json_bytes: bytes | None = None  # pre-serialised file (real maps: same for every scenario)
    ids: np.ndarray | None = None
    mid_points: np.ndarray | None = None  # (L, 2) lane mid points, same order as ids
    table: np.ndarray | None = None  # (rows, 4): (s, x, y, heading) of every lane centerline
    index: dict | None = None  # lane id -> row in ids / mids / flags
    flags: dict | None = None  # name -> (L,) bool arrays (vehicle, bike, inter, outer, ...)
    _near_cache: dict = field(default_factory=dict)

    def finalize(self) -> "MapData":
        """Fills each lane's arc lengths, headings, turn and `table` rows, the lookup arrays and flags; returns self."""
        for lane in self.lanes.values():
            lane.arc_length = cumulative_lengths(lane.center)
            lane.length = float(lane.arc_length[-1])
            lane.headings = vertex_headings(lane.center)
            lane.first_point = (float(lane.center[0, 0]), float(lane.center[0, 1]))
            lane.last_point = (float(lane.center[-1, 0]), float(lane.center[-1, 1]))
            lane.end_headings = (float(lane.headings[0]), float(lane.headings[-1]))
            turn = total_turn(lane.center) if len(lane.center) > 1 else 0.0
            lane.turn = "left" if turn > 0.6 else ("right" if turn < -0.6 else "straight")
        lanes = list(self.lanes.values())
        row = 0
        for lane in lanes:
            lane.first_row, lane.end_row = row, row + len(lane.center)
            row = lane.end_row
        self.table = np.concatenate([np.column_stack([lane.arc_length, lane.center, lane.headings])
                                     for lane in lanes])
        self.ids = np.array([lane.id for lane in lanes], dtype=np.int64)
        self.index = {lane.id: k for k, lane in enumerate(lanes)}
        self.mid_points = np.array([lane.center[len(lane.center) // 2] for lane in lanes])
        self.flags = {
            "vehicle": np.array([lane.lane_type in ("VEHICLE", "BUS") for lane in lanes]),
            "bike": np.array([lane.lane_type == "BIKE" for lane in lanes]),
            "inter": np.array([lane.is_intersection for lane in lanes]),
            "outer": np.array([not lane.is_intersection and lane.right_neighbor is None
                               for lane in lanes]),
            "left": np.array([lane.turn == "left" for lane in lanes]),
            "right": np.array([lane.turn == "right" for lane in lanes]),
            "long": np.array([lane.length > 6.0 for lane in lanes]),
            "to_inter": np.array([any(self.lanes[i].is_intersection for i in lane.successors
                                      if i in self.lanes) for lane in lanes]),
        }
        gaps = {side: np.array([self._gap(lane, side) for lane in lanes]) for side in ("left", "right")}
        self.flags["lc_left"] = ~np.isnan(gaps["left"])
        self.flags["lc_right"] = ~np.isnan(gaps["right"])
        self._near_cache = {}
        return self

    def _gap(self, lane: Lane, side: str) -> float:
        """Distance to a same-direction neighbour lane on `side` (nan: none to change into)."""
        neighbour_id = lane.left_neighbor if side == "left" else lane.right_neighbor
        other = self.lanes.get(neighbour_id) if neighbour_id is not None else None
        if other is None or other.lane_type != lane.lane_type or other.is_intersection \
                or lane.is_intersection:
            return np.nan
        middle = lane.center[len(lane.center) // 2]
        distances = np.hypot(*(other.center - middle).T)
        j = int(np.argmin(distances))
        direction = lane.center[-1] - lane.center[0]
        other_direction = other.center[-1] - other.center[0]
        if float(np.dot(direction, other_direction)) <= 0 or not 2.0 < distances[j] < 6.0:
            return np.nan
        return float(distances[j])

    def near(self, point: np.ndarray, radius: float, *flags: str) -> list[Lane]:
        """Lanes whose mid point is within radius of point and that have all `flags` (a leading
        "!" negates one), e.g. near(point, 60, "vehicle", "!inter"). Cached for the last points."""
        key = (float(point[0]), float(point[1]), radius, flags)
        cached = self._near_cache.get(key)
        if cached is not None:
            return cached
        if len(self._near_cache) > 64:
            self._near_cache.clear()
        selected = np.hypot(self.mid_points[:, 0] - point[0], self.mid_points[:, 1] - point[1]) < radius
        for flag in flags:
            selected &= ~self.flags[flag[1:]] if flag[0] == "!" else self.flags[flag]
        lanes = self._near_cache[key] = [self.lanes[int(i)] for i in self.ids[selected]]
        return lanes


@dataclass(eq=False)
class Route:
    """A path an agent moves along: pieces of lane centerlines with arc length s
    (s = 0 at the anchor lane's start), continued by straight lines beyond both ends.

    Pieces are row ranges of an (s, x, y, heading) table (the map's `table` for lanes);
    `eval_routes` evaluates many routes in one vectorised pass, `at` a single one.
    """

    pieces: list[tuple[np.ndarray, int, int, float, float]]
    # (table, first row, end row, s offset, heading offset)
    s_min: float  # range of s that lies on real lanes (outside it: straight extensions)
    s_max: float
    lanes: list[tuple[int, float, float]] = field(default_factory=list)  # (id, s0, s1)

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, 2) and path headings (T,) at arc lengths `s`."""
        positions, headings = eval_routes([self], np.asarray(s, dtype=float)[None])
        return positions[0], headings[0]

    def lane_turns(self, map_data: MapData, s_from: float, s_to: float) -> list[str]:
        """The turns ("left", "right", "straight") of the route's lanes overlapping s in (s_from, s_to)."""
        return [map_data.lanes[i].turn for i, start, end in self.lanes if end > s_from and start < s_to]


_ROUTE_SPACING_M = 1.0e5  # s spacing between routes packed into one interpolation table


@dataclass(eq=False)
class PackedRoutes:
    """Many routes packed into one (s, x, y, heading) table; route k's s is shifted by k * _ROUTE_SPACING_M."""

    arc_lengths: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    headings: np.ndarray
    s_min: np.ndarray  # (n, 1) real s range of each route
    s_max: np.ndarray
    arc_offsets: np.ndarray  # (n, 1) k * _ROUTE_SPACING_M

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, T, 2) and path headings (n, T); beyond a route's ends it continues
        straight along the end heading."""
        clipped = np.clip(s, self.s_min, self.s_max)
        query = (clipped + self.arc_offsets).ravel()
        x = np.interp(query, self.arc_lengths, self.xs).reshape(s.shape)
        y = np.interp(query, self.arc_lengths, self.ys).reshape(s.shape)
        heading = np.interp(query, self.arc_lengths, self.headings).reshape(s.shape)
        beyond = s - clipped
        return np.stack([x + beyond * np.cos(heading), y + beyond * np.sin(heading)], axis=-1), heading

    def sample(self, s: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Interpolate a per-row quantity of the packed table at arc lengths s (n, T)."""
        query = (np.clip(s, self.s_min, self.s_max) + self.arc_offsets).ravel()
        return np.interp(query, self.arc_lengths, values).reshape(s.shape)


def pack_routes(routes: list[Route]) -> PackedRoutes:
    """`routes` packed into one PackedRoutes table, each lane table copied once."""
    sources: dict[int, tuple[np.ndarray, int]] = {}  # id(table) -> (table, its first row in the packed table)
    packed_rows = 0
    starts, counts, arc_offsets, heading_offsets = [], [], [], []
    for k, route in enumerate(routes):
        for table, first_row, end_row, arc_offset, heading_offset in route.pieces:
            key = id(table)
            if key not in sources:
                sources[key] = (table, packed_rows)
                packed_rows += len(table)
            starts.append(sources[key][1] + first_row)
            counts.append(end_row - first_row)
            arc_offsets.append(arc_offset + k * _ROUTE_SPACING_M)
            heading_offsets.append(heading_offset)
    tables = [table for table, _ in sources.values()]
    all_rows = tables[0] if len(tables) == 1 else np.concatenate(tables)
    count_array = np.array(counts)
    first = np.cumsum(count_array) - count_array
    rows = np.repeat(np.array(starts) - first, count_array) + np.arange(int(count_array.sum()))
    packed = all_rows[rows]
    return PackedRoutes(packed[:, 0] + np.repeat(np.array(arc_offsets), count_array), packed[:, 1], packed[:, 2],
                        packed[:, 3] + np.repeat(np.array(heading_offsets), count_array),
                        np.array([route.s_min for route in routes])[:, None],
                        np.array([route.s_max for route in routes])[:, None],
                        (np.arange(len(routes)) * _ROUTE_SPACING_M)[:, None])


def eval_routes(routes: list[Route], s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, T, 2) and path headings (n, T) of route k at arc lengths s[k]."""
    return pack_routes(routes).at(s)


def polyline_route(points: np.ndarray, s_anchor_at: float = 0.0) -> Route:
    """Route along an arbitrary polyline (pedestrian paths), s = 0 at arc length s_anchor_at."""
    points = dedupe(points)
    s = cumulative_lengths(points)
    table = np.column_stack([s, points[:, 0], points[:, 1], vertex_headings(points)])
    return Route([(table, 0, len(table), -s_anchor_at, 0.0)], -s_anchor_at,
                 float(s[-1]) - s_anchor_at)


def _pick(map_data: MapData, candidates: list[int], rng: np.random.Generator, prefer: str | None) -> int:
    if prefer is not None:
        preferred = [c for c in candidates if map_data.lanes[c].turn == prefer]
        if preferred:
            candidates = preferred
    return candidates[int(rng.integers(len(candidates)))] if len(candidates) > 1 else candidates[0]


def lane_route(map_data: MapData, lane_id: int, rng: np.random.Generator, back_m: float = 150.0,
               forward_m: float = 220.0, prefer: str | None = "straight",
               same_type: bool = True) -> Route:
    """Route through `lane_id`, walking predecessors back_m metres and successors forward_m metres.

    `prefer` picks successors with that turn when several exist (None: any at random).
    s = 0 at the start of `lane_id`.
    """
    start = map_data.lanes[lane_id]
    bike = start.lane_type == "BIKE"

    def allowed(i: int) -> bool:  # bikes stay on bike lanes, vehicles on VEHICLE / BUS lanes
        lane = map_data.lanes[i]
        return not same_type or lane.is_intersection or (lane.lane_type == "BIKE") == bike

    behind: list[Lane] = []
    seen = {lane_id}
    current, travelled = start, 0.0
    while travelled < back_m:
        predecessors = [i for i in current.predecessors if i in map_data.lanes and i not in seen and allowed(i)]
        if not predecessors:
            break
        current = map_data.lanes[_pick(map_data, predecessors, rng, "straight")]
        seen.add(current.id)
        behind.append(current)
        travelled += current.length
    ahead: list[Lane] = [start]
    current, travelled = start, start.length
    while travelled < forward_m:
        successors = [i for i in current.successors if i in map_data.lanes and i not in seen and allowed(i)]
        if not successors:
            break
        current = map_data.lanes[_pick(map_data, successors, rng, prefer)]
        seen.add(current.id)
        ahead.append(current)
        travelled += current.length
    sequence = behind[::-1] + ahead
    placed = []  # (lane, first centerline point used, s of its start, heading offset)
    lanes = []
    total, origin = 0.0, 0.0
    previous_x = previous_y = previous_heading = 0.0
    for j, lane in enumerate(sequence):
        first_point, turns = 0, 0
        if j:
            gap = math.hypot(previous_x - lane.first_point[0], previous_y - lane.first_point[1])
            if gap < 0.5:
                first_point, gap = 1, 0.0
            turns = round((previous_heading - lane.end_headings[0]) / (2 * math.pi))
            total += gap
        if lane is start:
            origin = total
        placed.append((lane, first_point, total, 2 * math.pi * turns))
        lanes.append((lane.id, total, total + lane.length))
        total += lane.length
        previous_x, previous_y = lane.last_point
        previous_heading = lane.end_headings[1] + 2 * math.pi * turns
    table = map_data.table
    pieces = [(table, lane.first_row + first_point, lane.end_row, offset - origin, heading_offset)
              for lane, first_point, offset, heading_offset in placed]
    return Route(pieces, -origin, total - origin,
                 [(i, start_s - origin, end_s - origin) for i, start_s, end_s in lanes])
