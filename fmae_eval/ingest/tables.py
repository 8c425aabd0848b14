"""What ingest passes around: one scenario's rows, a batch of them, and failures."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa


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
        parts = [t if isinstance(t, TableBatch) else cls._single(t) for t in tables]
        return cls(
            tuple(s for p in parts for s in p.scenarios),
            pa.concat_tables([p.object_states for p in parts]),
            pa.concat_tables([p.lane_segments for p in parts]),
            tuple(n for p in parts for n in p.object_rows),
            tuple(n for p in parts for n in p.lane_rows),
        )

    @classmethod
    def _single(cls, t: ScenarioTables) -> TableBatch:
        return cls((t.scenario,), t.object_states, t.lane_segments, (t.object_states.num_rows,),
                   (t.lane_segments.num_rows,))

    def __len__(self) -> int:
        return len(self.scenarios)

    def split(self) -> list[ScenarioTables]:
        """One ScenarioTables per scenario (zero-copy slices)."""
        out, o, l = [], 0, 0
        for scenario, n_objects, n_lanes in zip(self.scenarios, self.object_rows, self.lane_rows):
            out.append(ScenarioTables(scenario["scenario_id"], scenario, self.object_states.slice(o, n_objects),
                                      self.lane_segments.slice(l, n_lanes)))
            o, l = o + n_objects, l + n_lanes
        return out


@dataclass(frozen=True)
class IngestFailure:
    source_uri: str
    scenario_id: str | None
    stage: str
    error: str


class BadInput(Exception):
    """A scenario's input is bad: the stage that found it and a one-line reason."""

    def __init__(self, stage: str, error: str) -> None:
        super().__init__(error)
        self.stage = stage
        self.error = error


def one_line(exc: BaseException) -> str:
    """An exception as one line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def dictionary_column(codes: Sequence[np.ndarray], names: Sequence[pa.Array]) -> pa.DictionaryArray:
    """Per-scenario dictionary codes and values as one dictionary array (values may repeat)."""
    offset = np.cumsum([0] + [len(n) for n in names[:-1]])
    indices = np.concatenate([c.astype(np.int32) + np.int32(o) for c, o in zip(codes, offset)])
    return pa.DictionaryArray.from_arrays(pa.array(indices), pa.concat_arrays(list(names)))


def index_within(counts: np.ndarray) -> np.ndarray:
    """0..n_i-1 for each group of n_i consecutive rows."""
    starts = np.cumsum(counts) - counts
    return (np.arange(int(counts.sum())) - np.repeat(starts, counts)).astype(np.int32)
