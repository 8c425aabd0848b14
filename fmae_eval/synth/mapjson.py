"""Fast writer for AV2 `log_map_archive_<id>.json` files.

The layout follows the AV2 motion-forecasting map files: top-level keys drivable_areas,
lane_segments, pedestrian_crossings (dicts keyed by the id as a string); lane segments carry
a centerline (z = 0.0, ~2 m spacing, as in the forecasting release), both boundaries as
{"x", "y", "z"} waypoint lists, mark types, neighbour ids and successor/predecessor lists.
Keys are in sorted order like the released files. Coordinates are written with 2 decimals.

Speed: a map's text skeleton (everything but the coordinates) is built once per map with a
NUL placeholder per number; each scenario then only transforms the coordinates and formats
them with vectorised numpy digit arithmetic (no per-float Python formatting).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .geometry import resample
from .lanes import MapData

_WAYPOINT_3D = '{"x": \x00, "y": \x00, "z": \x00}'  # NUL: a number goes here
_WAYPOINT_2D = '{"x": \x00, "y": \x00, "z": 0.0}'
_NUMBER_WIDTH = 14  # sign + 10 integer digits + "." + 2 decimals
_POWERS_OF_10 = 10 ** np.arange(1, 11, dtype=np.int64)


@lru_cache(maxsize=512)
def _waypoints_template(count: int, flat: bool) -> str:
    return "[" + ", ".join([_WAYPOINT_2D if flat else _WAYPOINT_3D] * count) + "]"


def json_centerline(center: np.ndarray, length: float) -> np.ndarray:
    """Forecasting-style centerline: evenly spaced waypoints ~2 m apart."""
    return resample(center, max(2, int(round(length / 2.0)) + 1))


@dataclass(eq=False)
class MapTemplate:
    """A map's JSON text with a slot per number, the waypoints to fill in and where each goes."""
    skeleton: np.ndarray  # uint8 text with NUL where numbers go
    placeholders: np.ndarray  # indices of the NULs
    xy: np.ndarray  # (P, 2) local coordinates of every waypoint, in file order
    z: np.ndarray  # (Q,) z of the waypoints that have one
    x_slot: np.ndarray  # (P,) number index of each waypoint's x (y is x_slot + 1)
    z_slot: np.ndarray  # (Q,) number index of each z
    n_numbers: int
    expanded: dict = field(default_factory=dict)  # width -> (skeleton with wide slots, slots)


def _id_list(ids: list[int]) -> str:
    return "[" + ", ".join(map(str, ids)) + "]"


def _optional_id(lane_id: int | None) -> str:
    return "null" if lane_id is None else str(lane_id)


def build_template(map_data: MapData) -> MapTemplate:
    """Text skeleton and coordinate arrays of a map (local frame)."""
    polylines: list[np.ndarray] = []

    def placeholders(waypoints: np.ndarray) -> str:
        polylines.append(waypoints)
        return _waypoints_template(len(waypoints), waypoints.shape[1] == 2)

    parts = ['{"drivable_areas": {']
    parts.append(", ".join(
        f'"{i}": {{"area_boundary": {placeholders(boundary)}, "id": {i}}}' for i, boundary in map_data.areas))
    parts.append('}, "lane_segments": {')
    lane_texts = []
    for lane in map_data.lanes.values():
        centerline = placeholders(json_centerline(lane.center, lane.length))
        left_boundary = placeholders(lane.left)
        lane_texts.append(
            f'"{lane.id}": {{"centerline": {centerline}, "id": {lane.id}, '
            f'"is_intersection": {"true" if lane.is_intersection else "false"}, '
            f'"lane_type": "{lane.lane_type}", "left_lane_boundary": {left_boundary}, '
            f'"left_lane_mark_type": "{lane.left_mark}", "left_neighbor_id": '
            f'{_optional_id(lane.left_neighbor)}, "predecessors": {_id_list(lane.predecessors)}, '
            f'"right_lane_boundary": {placeholders(lane.right)}, "right_lane_mark_type": '
            f'"{lane.right_mark}", "right_neighbor_id": {_optional_id(lane.right_neighbor)}, '
            f'"successors": {_id_list(lane.successors)}}}')
    parts.append(", ".join(lane_texts))
    parts.append('}, "pedestrian_crossings": {')
    crossing_texts = []
    for i, edge1, edge2 in map_data.crossings:
        first_edge = placeholders(edge1)
        crossing_texts.append(f'"{i}": {{"edge1": {first_edge}, "edge2": {placeholders(edge2)}, "id": {i}}}')
    parts.append(", ".join(crossing_texts))
    parts.append("}}")
    skeleton = np.frombuffer("".join(parts).encode("ascii"), dtype=np.uint8)
    placeholder_positions = np.flatnonzero(skeleton == 0)
    xy = np.vstack([p[:, :2] for p in polylines])
    has_z = np.concatenate([np.full(len(p), p.shape[1] == 3) for p in polylines])
    numbers_per_waypoint = np.where(has_z, 3, 2)
    x_slot = np.concatenate([[0], np.cumsum(numbers_per_waypoint)[:-1]])
    z = np.concatenate([p[:, 2] for p in polylines if p.shape[1] == 3]) if has_z.any() else np.zeros(0)
    template = MapTemplate(skeleton, placeholder_positions, xy, z, x_slot, x_slot[has_z] + 2,
                           int(numbers_per_waypoint.sum()))
    assert template.n_numbers == len(placeholder_positions)
    return template


def format_fixed2(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ASCII of each value with 2 decimals, right-aligned in (N, 14) uint8 (filler-padded on
    the left), and the lengths."""
    if not np.all(np.isfinite(values)) or np.abs(values).max(initial=0.0) >= 1e10:
        raise ValueError("map coordinates must be finite and below 1e10")
    width = _NUMBER_WIDTH
    cents = np.rint(np.abs(values) * 100.0).astype(np.int64)
    negative = (values < 0) & (cents > 0)
    integer_part, fraction = np.divmod(cents, 100)
    integer_digits = 1 + np.searchsorted(_POWERS_OF_10, integer_part, side="right")
    out = np.full((len(values), width), _FILL, dtype=np.uint8)
    out[:, width - 1] = 48 + fraction % 10  # 48: "0"
    out[:, width - 2] = 48 + fraction // 10
    out[:, width - 3] = 46  # "."
    rest = integer_part
    out[:, width - 4] = 48 + rest % 10
    for k in range(1, int(integer_digits.max(initial=1))):
        rest = rest // 10
        out[:, width - 4 - k] = np.where(k < integer_digits, 48 + rest % 10, _FILL)
    rows = np.flatnonzero(negative)
    out[rows, width - 4 - integer_digits[rows]] = 45  # "-"
    return out, 3 + integer_digits + negative


def _expanded(template: MapTemplate, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Skeleton with each placeholder widened to `width` filler bytes, and the slot indices."""
    cached = template.expanded.get(width)
    if cached is None:
        count = len(template.placeholders)
        slot_starts = template.placeholders + np.arange(count) * (width - 1)  # where each number slot begins
        out = np.full(len(template.skeleton) + count * (width - 1), _FILL, dtype=np.uint8)
        shift = np.zeros(len(template.skeleton), dtype=np.int64)
        shift[template.placeholders] = width - 1
        shift = np.cumsum(shift) - shift
        keep = np.flatnonzero(template.skeleton != 0)
        out[keep + shift[keep]] = template.skeleton[keep]
        slots = (slot_starts[:, None] + np.arange(width)[None, :]).ravel().astype(np.int32)
        cached = template.expanded[width] = (out, slots)
    return cached


_FILL = 1  # filler byte, removed after the numbers are written


def render(template: MapTemplate, rotation: np.ndarray | None = None,
           offset: np.ndarray | None = None) -> bytes:
    """File bytes with coordinates moved by `xy @ rotation.T + offset`."""
    xy = template.xy if rotation is None else template.xy @ rotation.T
    if offset is not None:
        xy = xy + offset
    values = np.empty(template.n_numbers)
    values[template.x_slot] = xy[:, 0]
    values[template.x_slot + 1] = xy[:, 1]
    values[template.z_slot] = template.z
    characters, lengths = format_fixed2(values)
    width = int(lengths.max())
    skeleton, slots = _expanded(template, width)
    out = skeleton.copy()
    out[slots] = characters[:, _NUMBER_WIDTH - width:].ravel()
    return out[out != _FILL].tobytes()


def map_to_json(map_data: MapData, rotation: np.ndarray | None = None,
                offset: np.ndarray | None = None) -> str:
    """Serialise a map to AV2 JSON text (convenience wrapper around build_template/render)."""
    return render(build_template(map_data), rotation, offset).decode("ascii")
