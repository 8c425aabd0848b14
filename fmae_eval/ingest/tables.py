"""What ingest passes around: one scenario's rows, a batch of them, and failures."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from fmae_eval.narrow import narrow

UNSPLIT = "unsplit"  # the split of a scenario whose input names none

FLOAT_COLUMNS: tuple[str, ...] = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")

# The columns of a `scenarios` row a reader produces (ingested_at is the writer's) and their types
# (schemas/001_scenarios.sql): every value is checked against its type when the row is built.
SCENARIO_TYPES: dict[str, pa.DataType] = {
    "scenario_id": pa.string(),
    "split": pa.string(),
    "city": pa.string(),
    "focal_track_id": pa.string(),
    "source": pa.string(),
    "source_uri": pa.string(),
    "map_uri": pa.string(),
    "num_timesteps": pa.int32(),
    "num_tracks": pa.int32(),
    "num_lane_segments": pa.int32(),
    "start_timestamp_ns": pa.int64(),
    "end_timestamp_ns": pa.int64(),
    # the ego track's id in the source file where the source renames it AV (WOMD's SDC id; migration
    # 051); a source that does not give it leaves it out (NULL)
    "ego_source_id": pa.string(),
}
SCENARIO_COLUMNS: tuple[str, ...] = tuple(SCENARIO_TYPES)


@dataclass(frozen=True)
class ScenarioTables:
    """One scenario, ready to insert: a row of `scenarios` and its child rows."""

    scenario_id: str
    scenario: dict
    object_states: pa.Table
    lane_segments: pa.Table
    drivable_areas: pa.Table = field(default_factory=lambda: empty_drivable_table())


@dataclass(frozen=True)
class TableBatch:
    """Several scenarios' rows as one pair of tables (cheap to pass between processes)."""

    scenarios: tuple[dict, ...]
    object_states: pa.Table
    lane_segments: pa.Table
    object_rows: tuple[int, ...]  # rows of each scenario, in order
    lane_rows: tuple[int, ...]
    # drivable_areas rows (schemas/045_drivable_areas.sql) and their count per scenario; a source
    # whose maps have none leaves both out (no scenario of the batch then has a drivable area)
    drivable_areas: pa.Table | None = None
    drivable_rows: tuple[int, ...] | None = None

    @property
    def drivable(self) -> pa.Table:
        """The batch's drivable_areas rows (an empty table when it has none)."""
        return empty_drivable_table() if self.drivable_areas is None else self.drivable_areas

    @property
    def drivable_counts(self) -> tuple[int, ...]:
        """drivable_areas rows of each scenario, in order."""
        return (0,) * len(self.scenarios) if self.drivable_rows is None else self.drivable_rows

    @classmethod
    def of(cls, tables: Sequence[ScenarioTables | TableBatch]) -> TableBatch:
        """One batch of `tables`, in order (scenarios and batches alike)."""
        parts = [t if isinstance(t, TableBatch) else cls._single(t) for t in tables]
        return cls(
            tuple(s for p in parts for s in p.scenarios),
            pa.concat_tables([p.object_states for p in parts]),
            pa.concat_tables([p.lane_segments for p in parts]),
            tuple(n for p in parts for n in p.object_rows),
            tuple(n for p in parts for n in p.lane_rows),
            pa.concat_tables([p.drivable for p in parts]),
            tuple(n for p in parts for n in p.drivable_counts),
        )

    @classmethod
    def concat(cls, batches: Sequence[TableBatch]) -> TableBatch | None:
        """Batches as one, each column in one chunk with one dictionary (as an Arrow IPC file needs
        it); None when there are none."""
        if not batches:
            return None
        if len(batches) == 1:
            return batches[0]
        joined = cls.of(batches)
        return cls(joined.scenarios, joined.object_states.combine_chunks(), joined.lane_segments.combine_chunks(),
                   joined.object_rows, joined.lane_rows, joined.drivable.combine_chunks(), joined.drivable_counts)

    @classmethod
    def _single(cls, t: ScenarioTables) -> TableBatch:
        return cls((t.scenario,), t.object_states, t.lane_segments, (t.object_states.num_rows,),
                   (t.lane_segments.num_rows,), t.drivable_areas, (t.drivable_areas.num_rows,))

    def __len__(self) -> int:
        return len(self.scenarios)

    def split(self) -> list[ScenarioTables]:
        """One ScenarioTables per scenario (zero-copy slices)."""
        out, object_at, lane_at, area_at = [], 0, 0, 0
        drivable = self.drivable
        for scenario, n_objects, n_lanes, n_areas in zip(self.scenarios, self.object_rows, self.lane_rows,
                                                         self.drivable_counts):
            out.append(ScenarioTables(scenario["scenario_id"], scenario, self.object_states.slice(object_at, n_objects),
                                      self.lane_segments.slice(lane_at, n_lanes), drivable.slice(area_at, n_areas)))
            object_at, lane_at, area_at = object_at + n_objects, lane_at + n_lanes, area_at + n_areas
        return out


class BadInput(Exception):
    """A scenario's input is bad: the stage that found it and a one-line reason."""

    def __init__(self, stage: str, error: str) -> None:
        super().__init__(error)
        self.stage = stage
        self.error = error


def scenarios_table(scenarios: Sequence[dict]) -> pa.Table:
    """`scenarios` rows as a table of SCENARIO_TYPES; raises OutOfRange naming a value that does not fit."""
    return pa.table({c: narrow([s.get(c) for s in scenarios], t, c) for c, t in SCENARIO_TYPES.items()})


def dictionary_column(codes: Sequence[np.ndarray], names: Sequence[pa.Array], column: str) -> pa.DictionaryArray:
    """Per-scenario dictionary codes and values as one dictionary array (values may repeat)."""
    offset = np.cumsum([0] + [len(n) for n in names[:-1]])
    indices = np.concatenate([c.astype(np.int64) + o for c, o in zip(codes, offset)])
    return pa.DictionaryArray.from_arrays(narrow(indices, pa.int32(), column), pa.concat_arrays(list(names)))


def index_within(counts: np.ndarray, column: str) -> pa.Array:
    """0..n_i-1 for each group of n_i consecutive rows, as an int32 column."""
    starts = np.cumsum(counts) - counts
    return narrow(np.arange(int(counts.sum())) - np.repeat(starts, counts), pa.int32(), column)


@dataclass(frozen=True)
class TrackRows:
    """One scenario's validated object rows as arrays; the object_states table is built once per
    chunk of scenarios (`object_states_table`), whatever source they were read from."""

    track_codes: np.ndarray  # indices into track_names
    track_names: pa.Array
    type_codes: np.ndarray  # indices into type_names
    type_names: pa.Array
    timestep: np.ndarray  # int16, range-checked
    observed: np.ndarray
    category: np.ndarray  # int8, range-checked
    floats: tuple[np.ndarray, ...]  # FLOAT_COLUMNS, in order

    def __len__(self) -> int:
        return len(self.timestep)


def object_states_table(scenario_ids: Sequence[str], tracks: Sequence[TrackRows]) -> pa.Table:
    """object_states rows of several scenarios (row_index: each row's position in its scenario)."""
    counts = np.array([len(t) for t in tracks], dtype=np.int64)
    ids = pa.array(list(scenario_ids), pa.string())
    columns = {
        "scenario_id": pa.DictionaryArray.from_arrays(
            pa.array(np.repeat(np.arange(len(tracks), dtype=np.int32), counts)), ids
        ),
        "track_id": dictionary_column([t.track_codes for t in tracks], [t.track_names for t in tracks], "track_id"),
        "timestep": pa.array(np.concatenate([t.timestep for t in tracks])),
        "observed": pa.array(np.concatenate([t.observed for t in tracks])),
        "object_type": dictionary_column([t.type_codes for t in tracks], [t.type_names for t in tracks], "object_type"),
        "object_category": pa.array(np.concatenate([t.category for t in tracks])),
    }
    for i, name in enumerate(FLOAT_COLUMNS):
        columns[name] = pa.array(np.concatenate([t.floats[i] for t in tracks]))
    columns["row_index"] = index_within(counts, "row_index")
    return pa.table(columns)


# The drivable_areas columns (schemas/045_drivable_areas.sql) a source produces.
DRIVABLE_TYPES: dict[str, pa.DataType] = {
    "scenario_id": pa.string(),
    "area_index": pa.int32(),
    "area_id": pa.int64(),
    "x": pa.list_(pa.float64()),
    "y": pa.list_(pa.float64()),
    "holes_x": pa.list_(pa.list_(pa.float64())),
    "holes_y": pa.list_(pa.list_(pa.float64())),
}
MIN_POLYGON_VERTICES = 3


@dataclass(frozen=True)
class DrivablePolygon:
    """One drivable-area polygon of a map: its exterior ring (x, y, metres, open: no repeated closing
    vertex) and its holes, each an (x, y) pair of the same kind; `area_id`: the map's id, if any."""

    area_id: int | None
    x: np.ndarray
    y: np.ndarray
    holes: tuple[tuple[np.ndarray, np.ndarray], ...] = ()


def polygon_ring(x: Sequence[float], y: Sequence[float], what: str) -> tuple[np.ndarray, np.ndarray]:
    """One ring as float64 arrays, a closing repeat of the first vertex dropped; BadInput ("read_map",
    naming `what`) for a ring that is not finite or has fewer than MIN_POLYGON_VERTICES vertices."""
    xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if xs.shape != ys.shape or xs.ndim != 1:
        raise BadInput("read_map", f"malformed drivable area {what}: its x and y lists differ in length")
    if not (np.isfinite(xs).all() and np.isfinite(ys).all()):
        raise BadInput("read_map", f"malformed drivable area {what}: a vertex is not finite")
    if len(xs) > 1 and xs[0] == xs[-1] and ys[0] == ys[-1]:
        xs, ys = xs[:-1], ys[:-1]
    if len(xs) < MIN_POLYGON_VERTICES:
        raise BadInput("read_map", f"malformed drivable area {what}: {len(xs)} distinct vertices, a polygon needs "
                                   f"at least {MIN_POLYGON_VERTICES}; fix or remove it in the map")
    return xs, ys


def empty_drivable_table() -> pa.Table:
    """drivable_areas rows of no scenario."""
    return pa.table({c: pa.array([], t) for c, t in DRIVABLE_TYPES.items()})


def drivable_table(scenario_ids: Sequence[str], polygons: Sequence[Sequence[DrivablePolygon]]) -> pa.Table:
    """drivable_areas rows of several scenarios (area_index: each polygon's position in its map)."""
    rows = [(sid, i, p) for sid, ps in zip(scenario_ids, polygons) for i, p in enumerate(ps)]
    if not rows:
        return empty_drivable_table()
    return pa.table({
        "scenario_id": pa.array([r[0] for r in rows], pa.string()),
        "area_index": pa.array([r[1] for r in rows], pa.int32()),
        "area_id": narrow([r[2].area_id for r in rows], pa.int64(), "area_id"),
        "x": pa.array([r[2].x for r in rows], DRIVABLE_TYPES["x"]),
        "y": pa.array([r[2].y for r in rows], DRIVABLE_TYPES["y"]),
        "holes_x": pa.array([[h[0] for h in r[2].holes] for r in rows], DRIVABLE_TYPES["holes_x"]),
        "holes_y": pa.array([[h[1] for h in r[2].holes] for r in rows], DRIVABLE_TYPES["holes_y"]),
    })
