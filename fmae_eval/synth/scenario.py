"""Assemble synthetic AV2 scenarios (tracks + map) and write them in the AV2 on-disk format."""

from __future__ import annotations

import bisect
import uuid
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import agents
from .geometry import rotation
from .lanes import MapData
from .mapjson import MapTemplate, build_template, render
from .procedural import build_procedural_map
from .realmap import city_and_map_id

CITIES = ("austin", "dearborn", "miami", "pittsburgh", "palo-alto", "washington-dc")
# Rough extents (m) of each city's AV2 map frame, used to place procedural maps.
CITY_BOX = {"austin": (-1500, 3500, -1000, 4000), "dearborn": (-500, 5000, 0, 4000),
            "miami": (-3000, 4500, -2000, 6000), "pittsburgh": (0, 7000, 0, 4000),
            "palo-alto": (-2000, 2000, -1000, 3000), "washington-dc": (-1000, 8000, 0, 5000)}
POOL = 128  # procedural map templates per seed (each scenario re-places one in a city frame)
NUM_STEPS = agents.NUM_STEPS
OBSERVED_STEPS = 50  # AV2: timesteps 0..49 observed, 50..109 to predict
CURRENT_STEP = OBSERVED_STEPS - 1

SCHEMA = pa.schema([
    ("observed", pa.bool_()), ("track_id", pa.string()), ("object_type", pa.string()),
    ("object_category", pa.int64()), ("timestep", pa.int64()), ("position_x", pa.float64()),
    ("position_y", pa.float64()), ("heading", pa.float64()), ("velocity_x", pa.float64()),
    ("velocity_y", pa.float64()), ("scenario_id", pa.string()),
    ("start_timestamp", pa.float64()), ("end_timestamp", pa.float64()),
    ("num_timestamps", pa.int64()), ("focal_track_id", pa.string()), ("city", pa.string()),
    ("map_id", pa.uint64()), ("slice_id", pa.string())])


@dataclass(frozen=True)
class TrackLabel:
    """What the generator made a track do (for tests and debugging)."""

    track_id: str
    object_type: str
    category: int
    behaviour: str  # cruise, accelerate, brake_stop, stopped, turn_left, turn_right,
    # lane_change_left, lane_change_right, parked, static, walk, cross, stand
    first_step: int
    last_step: int


@dataclass(eq=False)
class SynthScenario:
    """One synthetic scenario: its AV2 track table (a row per track and step), map JSON and per-track labels."""
    scenario_id: str
    city: str
    layout: str
    map_id: int
    table: pa.Table
    map_json: bytes
    labels: list[TrackLabel]


_CUMULATIVE_WEIGHTS: dict[int, tuple[list[str], list[float]]] = {}


def _weighted_choice(rng: np.random.Generator, weights: dict[str, float]) -> str:
    """A random key of `weights`, drawn in proportion to its weight."""
    cached = _CUMULATIVE_WEIGHTS.get(id(weights))
    if cached is None:
        keys = list(weights)
        cumulative = np.cumsum([weights[k] for k in keys])
        cached = _CUMULATIVE_WEIGHTS[id(weights)] = (keys, (cumulative / cumulative[-1]).tolist())
    keys, cumulative_share = cached
    return keys[min(bisect.bisect_right(cumulative_share, rng.random()), len(keys) - 1)]


# behaviour and object type weights (relative frequencies)
FOCAL_BEHAVIOURS = {
    "intersection": {"turn_left": 28, "turn_right": 22, "cruise": 20, "brake_stop": 15,
                     "accelerate": 15},
    "road": {"cruise": 25, "accelerate": 20, "brake_stop": 15, "lane_change_left": 20,
             "lane_change_right": 20},
    "real": {"turn_left": 20, "turn_right": 15, "cruise": 20, "brake_stop": 10,
             "accelerate": 15, "lane_change_left": 10, "lane_change_right": 10},
}
AV_BEHAVIOURS = {"cruise": 2, "accelerate": 1, "brake_stop": 1}
FULL_TRACK_TYPES = {"vehicle": 70, "pedestrian": 12, "bus": 5, "cyclist": 5, "static": 5,
                    "motorcyclist": 3}
FRAGMENT_TYPES = {"vehicle": 45, "pedestrian": 25, "static": 10, "cyclist": 5, "bus": 3,
                  "background": 5, "riderless_bicycle": 4, "motorcyclist": 1, "construction": 2}
VEHICLE_BEHAVIOURS = {"cruise": 22, "accelerate": 10, "brake_stop": 10, "stopped": 8, "turn_left": 8,
                      "turn_right": 8, "lane_change_left": 6, "lane_change_right": 6, "parked": 22}
BUS_BEHAVIOURS = {"cruise": 50, "brake_stop": 25, "accelerate": 15, "stopped": 10}
RIDER_BEHAVIOURS = {"cruise": 70, "accelerate": 15, "brake_stop": 15}
PEDESTRIAN_BEHAVIOURS = {"walk": 55, "cross": 20, "stand": 25}
# static objects: range (m) of their offset to the right of an outer lane's kerb
STATIC_OFFSETS_M = {"static": (1.8, 4.5), "construction": (-0.5, 1.5), "background": (2.0, 6.0),
                    "riderless_bicycle": (2.5, 5.0)}

# track categories (AV2's object_category)
TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK = 0, 1, 2, 3


def _make_agent(map_data: MapData, rng: np.random.Generator, object_type: str, reference: np.ndarray,
                radius: float) -> agents.Agent | None:
    if object_type == "vehicle":
        behaviour = _weighted_choice(rng, VEHICLE_BEHAVIOURS)
        if behaviour == "parked":
            return agents.parked(map_data, rng, "vehicle", "parked", reference, radius, 0.6, 1.9)
        agent = agents.lane_follower(map_data, rng, behaviour, "vehicle", reference, radius)
        return agent or agents.lane_follower(map_data, rng, "cruise", "vehicle", reference, radius)
    if object_type == "bus":
        return agents.lane_follower(map_data, rng, _weighted_choice(rng, BUS_BEHAVIOURS), "bus", reference, radius)
    if object_type == "motorcyclist":
        return agents.lane_follower(map_data, rng, _weighted_choice(rng, RIDER_BEHAVIOURS), "motorcyclist",
                                    reference, radius)
    if object_type == "cyclist":
        return agents.cyclist(map_data, rng, _weighted_choice(rng, RIDER_BEHAVIOURS), reference, radius)
    if object_type == "pedestrian":
        return agents.pedestrian(map_data, rng, _weighted_choice(rng, PEDESTRIAN_BEHAVIOURS), reference, radius)
    low, high = STATIC_OFFSETS_M[object_type]
    return agents.parked(map_data, rng, object_type, "static", reference, radius, low, high)


def _focal_agent(map_data: MapData, rng: np.random.Generator, center: np.ndarray) -> agents.Agent:
    """The focal agent: moving, near `center`, on mapped lanes for all 110 steps if possible."""
    kind = "real" if map_data.layout == "real" else (
        "intersection" if map_data.layout.startswith("intersection") else "road")
    best, best_coverage = None, -1
    for attempt in range(12):
        behaviour = _weighted_choice(rng, FOCAL_BEHAVIOURS[kind])
        radius = 35.0 if attempt < 6 else 80.0
        draw = rng.random()
        object_type = "vehicle" if draw < 0.9 else ("bus" if draw < 0.95 else (
            "cyclist" if draw < 0.98 else "motorcyclist"))
        if object_type == "cyclist":
            agent = agents.cyclist(map_data, rng, _weighted_choice(rng, RIDER_BEHAVIOURS), center, radius)
        else:
            window = (35, 66) if behaviour.startswith("turn") else (40, 76)
            agent = agents.lane_follower(map_data, rng, behaviour, object_type, center, radius,
                                         anchor_steps=window, tries=6)
        if agent is None or abs(float(agent.arc_length[-1] - agent.arc_length[0])) <= 5.0:
            continue
        coverage = agents.coverage(agent)
        if coverage > best_coverage:
            best, best_coverage = agent, coverage
        if coverage == NUM_STEPS:
            break
    if best is None:
        best = agents.lane_follower(map_data, rng, "cruise", "vehicle", center, 1e9, tries=8)
    if best is None:
        raise ValueError("map has no VEHICLE lane segment for the focal agent")
    agents.realise_all([best])
    return best


def _fragment_window(rng: np.random.Generator) -> tuple[int, int]:
    """Steps (first, last) a track fragment is observed: 5..100 steps, mostly short."""
    length = min(100, int(rng.gamma(1.6, 22.0)) + 5)
    first = int(rng.random() * (NUM_STEPS - length + 1))
    return first, first + length - 1


@lru_cache(maxsize=256)
def _pool_map(seed: int, k: int) -> tuple[MapData, MapTemplate, int]:
    rng = np.random.default_rng([seed, k, 0x5EED])
    map_data = build_procedural_map(rng)
    return map_data, build_template(map_data), int(rng.integers(10_000, 100_000))


@dataclass(frozen=True)
class _Placement:
    """A scenario's map and where it lies in the city frame (world = local @ rotation.T + offset)."""

    map_data: MapData
    city: str
    map_id: int
    rotation: np.ndarray  # (2, 2)
    offset: np.ndarray  # (2,)
    center: np.ndarray  # (2,) local point the focal agent starts near
    map_bytes: bytes


def _place_real_map(rng: np.random.Generator, city: str, real_map: MapData,
                    map_path: Path | None) -> _Placement:
    """The real map in its own frame; city and map id from its file name when it has them."""
    map_city, map_id = city_and_map_id(map_path) if map_path is not None else (None, None)
    map_id = map_id if map_id is not None else int(rng.integers(10_000, 100_000))
    mid_points = real_map.mid_points
    center = 0.5 * (mid_points.min(0) + mid_points.max(0))
    center = center + rng.uniform(-40, 40, size=2)
    return _Placement(real_map, map_city or city, map_id, np.eye(2), np.zeros(2), center, real_map.json_bytes)


def _place_procedural_map(rng: np.random.Generator, seed: int, city: str) -> _Placement:
    """One of the seed's procedural maps, turned and moved to a random place in the city's frame."""
    map_data, template, map_id = _pool_map(seed, int(rng.integers(POOL)))
    theta = rng.uniform(-np.pi, np.pi)
    x0, x1, y0, y1 = CITY_BOX[city]
    rotation_matrix, offset = rotation(theta), np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
    center = rng.uniform(-15, 15, size=2)
    return _Placement(map_data, city, map_id, rotation_matrix, offset, center,
                      render(template, rotation_matrix, offset))


@dataclass
class _Tracks:
    """The scenario's agents (focal first, then the AV), each with its observed steps and category."""

    agents: list[agents.Agent]
    windows: list[tuple[int, int]]  # (first, last) observed step
    categories: list[int]


def _populate(map_data: MapData, rng: np.random.Generator, focal: agents.Agent, reference: np.ndarray) -> _Tracks:
    """The AV and the other agents around `reference`, the focal agent's current position."""
    av = agents.lane_follower(map_data, rng, _weighted_choice(rng, AV_BEHAVIOURS), "vehicle", reference, 40.0,
                              tries=6) or agents.lane_follower(map_data, rng, "cruise", "vehicle", reference, 1e9)
    if av is None:
        raise ValueError("map has no non-intersection VEHICLE lane for the AV")
    num_total = int(np.clip(rng.normal(42, 14), 15, 80))
    num_full = int(min(rng.integers(4, 14), num_total - 2))
    tracks = _Tracks([focal, av], [(0, NUM_STEPS - 1), (0, NUM_STEPS - 1)], [FOCAL_TRACK, UNSCORED_TRACK])
    made_full = 0
    attempts = 0
    while len(tracks.agents) < num_total and attempts < 4 * num_total:
        attempts += 1
        full = made_full < num_full
        object_type = _weighted_choice(rng, FULL_TRACK_TYPES if full else FRAGMENT_TYPES)
        agent = _make_agent(map_data, rng, object_type, reference, 60.0 if full else 90.0)
        if agent is None:
            continue
        # tracks only exist while on mapped lanes (a route running off the map ends the track)
        first, last = agents.covered_run(agent)
        if full and (first, last) == (0, NUM_STEPS - 1):
            made_full += 1
            window, category = (first, last), UNSCORED_TRACK
        else:
            window_first, window_last = _fragment_window(rng)
            if full or window_last < first or window_first > last:
                window_first, window_last = first, last
            window, category = (max(window_first, first), min(window_last, last)), TRACK_FRAGMENT
            if window[1] - window[0] < 4:
                continue
        tracks.agents.append(agent)
        tracks.windows.append(window)
        tracks.categories.append(category)
    return tracks


def _mark_scored(rng: np.random.Generator, tracks: _Tracks, reference: np.ndarray) -> None:
    """Scored: ~60% of the full, non-static tracks near the focal agent (after the noise is added)."""
    for k in range(2, len(tracks.agents)):
        agent = tracks.agents[k]
        if tracks.categories[k] == UNSCORED_TRACK and agent.object_type != "static" and rng.random() < 0.6 and \
                float(np.hypot(*(agent.positions[CURRENT_STEP] - reference))) < 45.0:
            tracks.categories[k] = SCORED_TRACK


def _track_ids(rng: np.random.Generator, windows: list[tuple[int, int]]) -> list[str]:
    """Numeric strings growing with first appearance (as in AV2); the AV (index 1) is "AV"."""
    count = len(windows)
    first_seen = np.array([w[0] for w in windows], dtype=float) + rng.random(count) * 0.5
    first_seen[1] = np.inf
    order_seen = np.argsort(first_seen, kind="stable")
    track_number = int(rng.integers(100_000, 890_000))
    ids = [""] * count
    for i in order_seen:
        if i == 1:
            continue
        track_number += int(rng.integers(1, 60))
        ids[i] = str(track_number)
    ids[1] = "AV"
    return ids


def _repeated_string(value: str, length: int) -> pa.Array:
    """A string column holding `value` `length` times (built from buffers, without a Python list)."""
    encoded = value.encode("utf-8")
    offsets = np.arange(length + 1, dtype=np.int32) * len(encoded)
    return pa.Array.from_buffers(pa.string(), length, [None, pa.py_buffer(offsets), pa.py_buffer(encoded * length)])


def _track_table(rng: np.random.Generator, tracks: _Tracks, ids: list[str], order: list[int],
                 placement: _Placement, scenario_id: str, slice_id: str) -> pa.Table:
    """One row per observed (track, step), in the city frame, in AV2's column order (SCHEMA)."""
    rotation_matrix, offset = placement.rotation, placement.offset
    ordered = [tracks.agents[i] for i in order]
    positions = np.stack([a.positions for a in ordered]) @ rotation_matrix.T + offset
    velocities = np.stack([a.velocities for a in ordered]) @ rotation_matrix.T
    map_heading = float(np.arctan2(rotation_matrix[1, 0], rotation_matrix[0, 0]))
    headings = np.stack([a.heading for a in ordered]) + map_heading
    headings = (headings + np.pi) % (2 * np.pi) - np.pi
    steps = np.arange(NUM_STEPS)
    windows = np.array([tracks.windows[i] for i in order])
    observed = (steps >= windows[:, :1]) & (steps <= windows[:, 1:])
    rows = np.flatnonzero(observed.ravel())
    track_index = pa.array(np.repeat(np.arange(len(order), dtype=np.int32), observed.sum(axis=1)))
    timesteps = np.tile(steps, len(order))[rows]
    num_rows = len(rows)
    start_ns = int(rng.integers(315_900_000, 317_000_000)) * 1_000_000_000 + int(
        rng.integers(0, 1_000_000_000))
    columns = [
        pa.array(timesteps < OBSERVED_STEPS),
        pa.array([ids[i] for i in order], pa.string()).take(track_index),
        pa.array([a.object_type for a in ordered], pa.string()).take(track_index),
        pa.array(np.array([tracks.categories[i] for i in order], dtype=np.int64)).take(track_index),
        pa.array(timesteps.astype(np.int64)),
        pa.array(positions[..., 0].ravel()[rows]), pa.array(positions[..., 1].ravel()[rows]),
        pa.array(headings.ravel()[rows]),
        pa.array(velocities[..., 0].ravel()[rows]), pa.array(velocities[..., 1].ravel()[rows]),
        _repeated_string(scenario_id, num_rows),
        pa.array(np.full(num_rows, float(start_ns))),
        pa.array(np.full(num_rows, float(start_ns + (NUM_STEPS - 1) * 100_000_000))),
        pa.array(np.full(num_rows, NUM_STEPS, dtype=np.int64)),
        _repeated_string(ids[0], num_rows), _repeated_string(placement.city, num_rows),
        pa.array(np.full(num_rows, placement.map_id, dtype=np.uint64)), _repeated_string(slice_id, num_rows)]
    return pa.Table.from_arrays(columns, schema=SCHEMA)


def generate_scenario(index: int, seed: int = 0, real_map: MapData | None = None,
                      map_path: Path | None = None) -> SynthScenario:
    """Scenario number `index` of the dataset for `seed` (independent of how many are made)."""
    seed = int(seed) % (1 << 64)
    rng = np.random.default_rng([seed, int(index)])
    scenario_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    slice_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    city = CITIES[(index + seed) % len(CITIES)]
    if real_map is not None:
        placement = _place_real_map(rng, city, real_map, map_path)
    else:
        placement = _place_procedural_map(rng, seed, city)

    focal = _focal_agent(placement.map_data, rng, placement.center)
    reference = focal.positions[CURRENT_STEP]  # the focal agent's current position, before the noise
    tracks = _populate(placement.map_data, rng, focal, reference)
    agents.finish_all(rng, tracks.agents)
    _mark_scored(rng, tracks, reference)
    ids = _track_ids(rng, tracks.windows)
    order = sorted(range(len(ids)), key=lambda i: ids[i])
    table = _track_table(rng, tracks, ids, order, placement, scenario_id, slice_id)
    labels = [TrackLabel(ids[i], tracks.agents[i].object_type, tracks.categories[i], tracks.agents[i].behaviour,
                         tracks.windows[i][0], tracks.windows[i][1]) for i in order]
    return SynthScenario(scenario_id, placement.city, placement.map_data.layout, placement.map_id, table,
                         placement.map_bytes, labels)
