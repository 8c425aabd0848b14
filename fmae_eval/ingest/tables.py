"""What ingest passes around: one scenario's rows, a batch of them, and failures."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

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
}
SCENARIO_COLUMNS: tuple[str, ...] = tuple(SCENARIO_TYPES)


@dataclass(frozen=True)
class ScenarioTables:
    """One scenario, ready to insert: a row of `scenarios` and its child rows."""

    scenario_id: str
    scenario: dict
    object_states: pa.Table
    lane_segments: pa.Table


@dataclass(frozen=True)
class TableBatch:
    """Several scenarios' rows as one pair of tables (cheap to pass between processes)."""

    scenarios: tuple[dict, ...]
    object_states: pa.Table
    lane_segments: pa.Table
    object_rows: tuple[int, ...]  # rows of each scenario, in order
    lane_rows: tuple[int, ...]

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
                   joined.object_rows, joined.lane_rows)

    @classmethod
    def _single(cls, t: ScenarioTables) -> TableBatch:
        return cls((t.scenario,), t.object_states, t.lane_segments, (t.object_states.num_rows,),
                   (t.lane_segments.num_rows,))

    def __len__(self) -> int:
        return len(self.scenarios)

    def split(self) -> list[ScenarioTables]:
        """One ScenarioTables per scenario (zero-copy slices)."""
        out, object_at, lane_at = [], 0, 0
        for scenario, n_objects, n_lanes in zip(self.scenarios, self.object_rows, self.lane_rows):
            out.append(ScenarioTables(scenario["scenario_id"], scenario, self.object_states.slice(object_at, n_objects),
                                      self.lane_segments.slice(lane_at, n_lanes)))
            object_at, lane_at = object_at + n_objects, lane_at + n_lanes
        return out


class BadInput(Exception):
    """A scenario's input is bad: the stage that found it and a one-line reason."""

    def __init__(self, stage: str, error: str) -> None:
        super().__init__(error)
        self.stage = stage
        self.error = error


def scenarios_table(scenarios: Sequence[dict]) -> pa.Table:
    """`scenarios` rows as a table of SCENARIO_TYPES; raises OutOfRange naming a value that does not fit."""
    return pa.table({c: narrow([s[c] for s in scenarios], t, c) for c, t in SCENARIO_TYPES.items()})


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
