"""Procedural AV2-like maps: straight roads, curves, 3/4-way intersections with turn pockets.

Maps are built in a local frame around the origin (the focal agent's neighbourhood) and later
moved to a city frame by a rigid transform. Traffic drives on the right (US cities).
"""

from __future__ import annotations

import numpy as np

from .geometry import (
    bezier,
    downsample_boundary,
    integrate_curvature,
    left_normals,
    smoothstep,
)
from .lanes import Lane, MapData

LAYOUTS = ("straight", "curve", "intersection4", "intersection3")
LAYOUT_PROBABILITIES = (0.2, 0.25, 0.4, 0.15)
BIKE_LANE_WIDTH_M = 1.7


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.lanes: dict[int, Lane] = {}
        self.areas: list[tuple[int, np.ndarray]] = []
        self.crossings: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._next_lane_id = int(rng.integers(20_000_000, 400_000_000))
        self._next_other_id = int(rng.integers(1_000_000, 20_000_000))
        self.base_height = float(rng.uniform(-5.0, 250.0))
        self.grade = rng.uniform(-0.03, 0.03, size=2)

    def new_id(self) -> int:
        self._next_lane_id += int(self.rng.integers(1, 40))
        return self._next_lane_id

    def other_id(self) -> int:
        self._next_other_id += int(self.rng.integers(1, 30))
        return self._next_other_id

    def with_height(self, xy: np.ndarray) -> np.ndarray:
        """(n, 3) points: xy on the map's tilted ground plane."""
        heights = self.base_height + xy[:, 0] * self.grade[0] + xy[:, 1] * self.grade[1]
        return np.column_stack([xy[:, :2], heights])

    def lane(self, center: np.ndarray, left: np.ndarray, right: np.ndarray, width: float,
             **fields) -> Lane:
        rng = self.rng
        new_lane = Lane(id=self.new_id(), center=center,
                        left=self.with_height(downsample_boundary(left, rng)),
                        right=self.with_height(downsample_boundary(right, rng)), width=width, **fields)
        self.lanes[new_lane.id] = new_lane
        return new_lane

    def offset_lane(self, reference: np.ndarray, normals: np.ndarray, offset, width: float, forward: bool,
                    **fields) -> Lane:
        """Lane parallel to a reference line at lateral offset `offset` (left positive)."""
        offset = np.asarray(offset, dtype=float)
        offset = offset[:, None] if offset.ndim else offset
        center = reference + normals * offset
        left = reference + normals * (offset + width / 2)
        right = reference + normals * (offset - width / 2)
        if forward:
            return self.lane(center, left, right, width, **fields)
        return self.lane(center[::-1], right[::-1], left[::-1], width, **fields)

    def connector(self, source: Lane, destination: Lane, **fields) -> Lane:
        p0, p1 = source.center[-1], destination.center[0]
        source_direction = source.center[-1] - source.center[-2]
        destination_direction = destination.center[1] - destination.center[0]
        center = bezier(p0, float(np.arctan2(source_direction[1], source_direction[0])), p1,
                        float(np.arctan2(destination_direction[1], destination_direction[0])))
        width = 0.5 * (source.width + destination.width)
        normals = left_normals(center)
        new_lane = self.lane(center, center + normals * width / 2, center - normals * width / 2, width,
                             lane_type=source.lane_type, is_intersection=True, **fields)
        link(source, new_lane)
        link(new_lane, destination)
        return new_lane

    def polygon(self, corners: np.ndarray, step: float = 12.0) -> None:
        """Closed drivable-area polygon through corners, with waypoints every ~step metres."""
        points = []
        for start, end in zip(corners, np.roll(corners, -1, axis=0)):
            pieces = max(1, int(np.hypot(*(end - start)) / step))
            t = np.linspace(0, 1, pieces, endpoint=False)[:, None]
            points.append(start + (end - start) * t)
        self.areas.append((self.other_id(), self.with_height(np.vstack(points))))

    def crossing(self, center: np.ndarray, along: np.ndarray, across: np.ndarray, half_width: float) -> None:
        """Crosswalk centred at `center`, `half_width` metres either side along `across`, ~3 m deep."""
        half_depth = self.rng.uniform(2.5, 4.0) / 2
        edge1 = np.array([center - along * half_depth - across * half_width,
                          center - along * half_depth + across * half_width])
        edge2 = np.array([center + along * half_depth - across * half_width,
                          center + along * half_depth + across * half_width])
        self.crossings.append((self.other_id(), self.with_height(edge1), self.with_height(edge2)))

    def done(self, layout: str) -> MapData:
        return MapData(self.lanes, self.areas, self.crossings, layout).finalize()


def link(before: Lane, after: Lane) -> None:
    """Makes `after` a successor of `before` (and `before` its predecessor)."""
    before.successors.append(after.id)
    after.predecessors.append(before.id)


def _neighbours(row: list[Lane]) -> None:
    """row: lanes of one direction and slice, ordered from the median outwards."""
    for inner, outer in zip(row[:-1], row[1:]):
        inner.right_neighbor, outer.left_neighbor = outer.id, inner.id


def _breaks(rng: np.random.Generator, total: int, fixed: list[int], min_gap: int = 20,
            max_gap: int = 55) -> list[int]:
    """Vertex indices where a road's lane segments end: `fixed`, then random gaps up to `total`."""
    out = list(fixed)
    position = out[-1]
    while True:
        position += int(rng.integers(min_gap, max_gap))
        if position >= total - 12:
            break
        out.append(position)
    out.append(total)
    return out


def _road_lanes(builder: _Builder, reference: np.ndarray, breaks: list[int], num_forward: int,
                num_backward: int, lane_width: float, median: float, bike: bool, outer_marks: str) -> dict:
    """Lanes of a two-way road along `reference`, split at vertex indices `breaks`.

    Returns {"f": [[lanes of slice j from median out]...], "b": [...]} with forward ("f",
    along reference) and backward ("b") directions; slices in reference order.
    """
    normals = left_normals(reference)
    rows: dict[str, list[list[Lane]]] = {"f": [], "b": []}
    yellow = "DOUBLE_SOLID_YELLOW" if median == 0 else "SOLID_YELLOW"
    for first, last in zip(breaks[:-1], breaks[1:]):
        piece, piece_normals = reference[first:last + 1], normals[first:last + 1]
        for direction, count, sign in (("f", num_forward, -1.0), ("b", num_backward, 1.0)):
            row = []
            for i in range(count):
                offset = sign * (median / 2 + (i + 0.5) * lane_width)
                left_mark = yellow if i == 0 else "DASHED_WHITE"
                if num_backward == 0 and i == 0:
                    left_mark = "SOLID_WHITE"
                right_mark = "DASHED_WHITE" if i < count - 1 else ("SOLID_WHITE" if bike else outer_marks)
                row.append(builder.offset_lane(piece, piece_normals, offset, lane_width, direction == "f",
                                               left_mark=left_mark, right_mark=right_mark))
            if bike and count:
                offset = sign * (median / 2 + count * lane_width + BIKE_LANE_WIDTH_M / 2)
                row.append(builder.offset_lane(piece, piece_normals, offset, BIKE_LANE_WIDTH_M, direction == "f",
                                               lane_type="BIKE", left_mark="SOLID_WHITE", right_mark="NONE"))
            _neighbours(row)
            rows[direction].append(row)
    for direction, forward in (("f", True), ("b", False)):
        slices = rows[direction] if forward else rows[direction][::-1]
        for previous, following in zip(slices[:-1], slices[1:]):
            for lane, next_lane in zip(previous, following):
                link(lane, next_lane)
    return rows


def _road(builder: _Builder, curved: bool) -> None:
    rng = builder.rng
    lane_width = float(rng.uniform(3.2, 3.9))
    num_forward = int(rng.choice((1, 2, 2, 3)))
    num_backward = int(rng.choice((0, 1, 1, 2, 2, 3))) if num_forward > 1 else int(rng.choice((1, 2)))
    median = lane_width if rng.random() < 0.25 else 0.0
    bike = rng.random() < 0.35
    length = int(rng.integers(260, 320))
    kappa = np.full(length + 1, rng.normal(0.0, 2e-4))
    if curved:
        radius = rng.uniform(45.0, 250.0) * rng.choice((-1.0, 1.0))
        turn = rng.uniform(np.deg2rad(30), np.deg2rad(110))
        half_length = int(min(abs(radius) * turn / 2, length / 2 - 25))
        middle = length // 2 + int(rng.integers(-25, 26))
        kappa[max(0, middle - half_length):middle + half_length] = 1.0 / radius
        if rng.random() < 0.35:  # S-curve
            kappa[middle:middle + half_length] = -1.0 / radius
    reference = integrate_curvature(kappa, 1.0)
    reference -= reference[length // 2]
    breaks = _breaks(rng, length, [0], 12, 45)
    marks = "SOLID_WHITE" if rng.random() < 0.5 else "NONE"
    _road_lanes(builder, reference, breaks, num_forward, num_backward, lane_width, median, bike, marks)
    half_width = median / 2 + max(num_forward, num_backward) * lane_width + (BIKE_LANE_WIDTH_M if bike else 0.0)
    normals = left_normals(reference)
    step = 6
    left = reference[::step] + normals[::step] * (
        median / 2 + num_backward * lane_width + (BIKE_LANE_WIDTH_M if bike and num_backward else 0))
    right = reference[::step] - normals[::step] * (
        median / 2 + num_forward * lane_width + (BIKE_LANE_WIDTH_M if bike else 0))
    builder.areas.append((builder.other_id(), builder.with_height(np.vstack([left, right[::-1]]))))
    if rng.random() < 0.5:
        k = int(rng.integers(length // 2 - 60, length // 2 + 60))
        tangent = reference[k + 1] - reference[k - 1]
        tangent /= np.hypot(*tangent)
        builder.crossing(reference[k], tangent, np.array([-tangent[1], tangent[0]]), half_width + 0.5)


def _intersection(builder: _Builder, num_arms: int) -> None:
    rng = builder.rng
    lane_width = float(rng.uniform(3.2, 3.9))
    roads = []  # the two crossing roads: (lanes per direction, median, bike lane, half width)
    for road in range(2):
        num_lanes = int(rng.choice((1, 2, 2, 3) if road == 0 else (1, 1, 2)))
        median = lane_width if rng.random() < 0.5 else 0.0  # a median means left-turn pockets
        bike = rng.random() < 0.3
        roads.append((num_lanes, median, bike,
                      median / 2 + num_lanes * lane_width + (BIKE_LANE_WIDTH_M if bike else 0.0)))
    arms = list(range(4))
    if num_arms == 3:
        arms.remove(int(rng.integers(4)))
    marks = "SOLID_WHITE" if rng.random() < 0.5 else "NONE"
    arm_info = {}
    for arm in arms:
        num_lanes, median, bike, half_width = roads[arm % 2]
        angle = arm * np.pi / 2 + rng.normal(0.0, 0.08)
        direction = np.array([np.cos(angle), np.sin(angle)])
        mouth = roads[(arm + 1) % 2][3] + rng.uniform(2.0, 5.0)
        length = int(rng.integers(100, 150))
        reference = (mouth + np.arange(length + 1, dtype=float))[:, None] * direction
        pocket = median > 0
        pocket_length = int(rng.integers(28, 45))
        breaks = _breaks(rng, length, [0, pocket_length, pocket_length + 15] if pocket else [0])
        rows = _road_lanes(builder, reference, breaks, num_lanes, num_lanes, lane_width, median, bike, marks)
        normals = left_normals(reference)
        pocket_lane = None
        if pocket:
            # taper from the innermost incoming lane into the median, then the pocket lane
            pocket_start, pocket_end, taper_end = breaks[0], breaks[1], breaks[2]
            taper_reference = reference[pocket_end:taper_end + 1]
            offset = (median / 2 + 0.5 * lane_width) * smoothstep(np.linspace(0.0, 1.0, len(taper_reference)))
            taper = builder.offset_lane(taper_reference, normals[pocket_end:taper_end + 1], offset, lane_width,
                                        False)
            pocket_lane = builder.offset_lane(reference[pocket_start:pocket_end + 1],
                                              normals[pocket_start:pocket_end + 1], 0.0, lane_width, False,
                                              left_mark="SOLID_YELLOW", right_mark="DASHED_WHITE")
            link(rows["b"][2][0], taper)
            link(taper, pocket_lane)
            inner = rows["b"][0][0]
            inner.left_neighbor, pocket_lane.right_neighbor = pocket_lane.id, inner.id
        arm_info[arm] = dict(direction=direction, outgoing=rows["f"][0], incoming=rows["b"][0],
                             pocket=pocket_lane, num_lanes=num_lanes, bike=bike, mouth=mouth,
                             half_width=half_width, length=length)
        far_end = reference[-1]
        across = normals[0]
        builder.polygon(np.array([reference[0] - across * half_width, far_end - across * half_width,
                                  far_end + across * half_width, reference[0] + across * half_width]))
        builder.crossing(reference[0] + direction * rng.uniform(1.5, 3.0), direction, across, half_width)
    # connectors
    for arm in arms:
        source = arm_info[arm]
        for quarter_turns, kind in ((2, "straight"), (1, "right"), (3, "left")):
            target_arm = (arm + quarter_turns) % 4
            if target_arm not in arm_info:
                continue
            target = arm_info[target_arm]
            if kind == "straight":
                for i in range(min(source["num_lanes"], target["num_lanes"])):
                    builder.connector(source["incoming"][i], target["outgoing"][i])
                if source["bike"] and target["bike"]:
                    builder.connector(source["incoming"][source["num_lanes"]],
                                      target["outgoing"][target["num_lanes"]])
            elif kind == "right":
                builder.connector(source["incoming"][source["num_lanes"] - 1],
                                  target["outgoing"][target["num_lanes"] - 1])
            else:
                from_lane = source["pocket"] if source["pocket"] is not None else source["incoming"][0]
                builder.connector(from_lane, target["outgoing"][0])
    corners = []
    for arm in arms:
        info = arm_info[arm]
        across = np.array([-info["direction"][1], info["direction"][0]])
        mouth_center = info["direction"] * info["mouth"]
        corners += [mouth_center - across * info["half_width"], mouth_center + across * info["half_width"]]
    builder.polygon(np.array(corners), step=8.0)


def build_procedural_map(rng: np.random.Generator, layout: str | None = None) -> MapData:
    """A random local-frame map of the given (or a random) layout."""
    if layout is None:
        layout = str(rng.choice(LAYOUTS, p=LAYOUT_PROBABILITIES))
    builder = _Builder(rng)
    if layout == "straight":
        _road(builder, curved=False)
    elif layout == "curve":
        _road(builder, curved=True)
    elif layout == "intersection4":
        _intersection(builder, 4)
    elif layout == "intersection3":
        _intersection(builder, 3)
    else:
        raise ValueError(f"unknown synthetic map layout {layout!r}; use one of {LAYOUTS}")
    return builder.done(layout)
