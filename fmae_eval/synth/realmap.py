"""Load a real AV2 map JSON (log_map_archive_*.json) into the synthetic generator's lane graph."""

from __future__ import annotations

import json
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from .geometry import cumulative_lengths, dedupe, resample
from .lanes import Lane, MapData
from .mapjson import build_template, render

# AV2 map file names end in "____<CODE>_city_<map id>"; the codes map to the dataset's city names.
CITY_CODES = {"ATX": "austin", "DTW": "dearborn", "MIA": "miami", "PIT": "pittsburgh",
              "PAO": "palo-alto", "WDC": "washington-dc"}
_NAME = re.compile(r"____([A-Z]{3})_city_(\d+)")


def _bad(path: Path, why: str) -> ValueError:
    return ValueError(f"{path}: not a valid AV2 map JSON ({why}); pass a log_map_archive_*.json "
                      f"file from an AV2 dataset (e.g. the maps/ folder of the sensor dataset)")


def _waypoints(path: Path, raw, what: str) -> np.ndarray:
    try:
        waypoints = np.array([[float(p["x"]), float(p["y"]), float(p.get("z", 0.0))] for p in raw])
    except (TypeError, KeyError, ValueError, AttributeError) as e:
        raise _bad(path, f"{what} has malformed waypoints: {e!r}") from None
    if waypoints.ndim != 2 or len(waypoints) < 1 or not np.all(np.isfinite(waypoints)):
        raise _bad(path, f"{what} has no finite waypoints")
    return waypoints


def _optional_int(value) -> int | None:
    return None if value is None else int(value)


def _center(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Dense (~1 m) centerline: both boundaries resampled to the same count and averaged."""
    left_length = cumulative_lengths(dedupe(left))[-1]
    right_length = cumulative_lengths(dedupe(right))[-1]
    n = max(3, int(np.ceil(max(left_length, right_length))) + 1)
    center = 0.5 * (resample(left[:, :2], n) + resample(right[:, :2], n))
    center = dedupe(center, eps=1e-2)
    if len(center) < 2:  # degenerate (zero-length) lane: give it a tiny extent along left boundary
        center = np.vstack([center[:1], center[:1] + 1e-2])
    return center


def parse_map(path: Path) -> MapData:
    """Parse a map file; raises ValueError with a one-line message if it is not an AV2 map."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: map file not found; pass an existing AV2 "
                         f"log_map_archive_*.json file")
    try:
        data = json.loads(path.read_bytes())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _bad(path, f"cannot read JSON: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("lane_segments"), dict):
        raise _bad(path, "no 'lane_segments' object")
    from av2.map.lane_segment import (  # lazy: av2's map module (scipy): only for maps av2's loader must read
        LaneMarkType,
        LaneType,
    )

    lane_types = {t.value for t in LaneType}
    mark_types = {t.value for t in LaneMarkType}
    lanes: dict[int, Lane] = {}
    keys = ("id", "lane_type", "left_lane_boundary", "right_lane_boundary", "successors",
            "predecessors", "is_intersection")
    for raw in data["lane_segments"].values():
        if not isinstance(raw, dict) or any(k not in raw for k in keys):
            raise _bad(path, f"a lane segment lacks one of {', '.join(keys)}")
        try:
            lane_id = int(raw["id"])
        except (TypeError, ValueError):
            raise _bad(path, f"lane id {raw['id']!r} is not an integer") from None
        left = _waypoints(path, raw["left_lane_boundary"], f"lane {lane_id} left boundary")
        right = _waypoints(path, raw["right_lane_boundary"], f"lane {lane_id} right boundary")
        if len(left) < 2 and len(right) < 2:
            raise _bad(path, f"lane {lane_id} boundaries have fewer than 2 waypoints")
        center = _center(left if len(left) > 1 else np.repeat(left, 2, 0),
                         right if len(right) > 1 else np.repeat(right, 2, 0))
        width = float(np.mean(np.hypot(*(resample(left[:, :2], 10) - resample(right[:, :2], 10)).T)))
        lane_type = str(raw["lane_type"])
        marks = (str(raw.get("left_lane_mark_type", "NONE")),
                 str(raw.get("right_lane_mark_type", "NONE")))
        if lane_type not in lane_types or any(mark not in mark_types for mark in marks):
            raise _bad(path, f"lane {lane_id} has an unknown lane or mark type")
        lanes[lane_id] = Lane(
            id=lane_id, center=center, left=left, right=right, width=max(width, 0.5),
            lane_type=lane_type, is_intersection=bool(raw["is_intersection"]),
            left_mark=marks[0], right_mark=marks[1],
            successors=[int(i) for i in raw["successors"]],
            predecessors=[int(i) for i in raw["predecessors"]],
            left_neighbor=_optional_int(raw.get("left_neighbor_id")),
            right_neighbor=_optional_int(raw.get("right_neighbor_id")))
    if not any(lane.lane_type == "VEHICLE" for lane in lanes.values()):
        raise _bad(path, "no VEHICLE lane segments to place agents on")
    areas = []
    for raw in (data.get("drivable_areas") or {}).values():
        areas.append((int(raw["id"]), _waypoints(path, raw["area_boundary"], "drivable area")))
    crossings = []
    for raw in (data.get("pedestrian_crossings") or {}).values():
        edge1 = _waypoints(path, raw["edge1"], "pedestrian crossing")
        edge2 = _waypoints(path, raw["edge2"], "pedestrian crossing")
        if len(edge1) >= 2 and len(edge2) >= 2:
            crossings.append((int(raw["id"]), edge1[:2], edge2[:2]))
    return MapData(lanes, areas, crossings, "real").finalize()


def city_and_map_id(path: Path) -> tuple[str | None, int | None]:
    """City name and numeric map id encoded in an AV2 map file name, if present."""
    match = _NAME.search(Path(path).name)
    if not match:
        return None, None
    return CITY_CODES.get(match.group(1)), int(match.group(2))


@lru_cache(maxsize=8)
def _load(path: str, mtime_ns: int, size: int) -> MapData:
    map_data = parse_map(Path(path))
    map_data.json_bytes = render(build_template(map_data))
    return map_data


def load_real_map(path: Path) -> MapData:
    """Parsed (and cached) real map; `json_bytes` holds the file to write for each scenario."""
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        raise ValueError(f"{path}: map file not found; pass an existing AV2 "
                         f"log_map_archive_*.json file") from None
    return _load(str(path.resolve()), stat.st_mtime_ns, stat.st_size)
