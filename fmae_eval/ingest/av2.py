"""Reading one AV2 scenario (tracks parquet + map JSON) into Arrow tables for the raw tables.

`read_av2_scenario` never raises for bad input: it returns an `IngestFailure` naming the
file, the stage and a one-line reason, so one broken scenario never stops a run.
"""

from __future__ import annotations

import contextlib
import gc
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import msgspec
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX, CENTERLINE_NUM_POINTS
from fmae_eval.geometry import midpoint_lines
from fmae_eval.ingest.discover import ScenarioSource

TRACK_COLUMNS: tuple[str, ...] = (
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "focal_track_id",
    "city",
)
DICTIONARY_COLUMNS: tuple[str, ...] = ("track_id", "object_type", "scenario_id", "focal_track_id", "city")
MAX_TIMESTEP_SPAN = 100_000  # AV2 uses 0..109; anything wider is not a scenario
OPTIONAL_TRACK_COLUMNS: tuple[str, ...] = ("start_timestamp", "end_timestamp")
FLOAT_COLUMNS: tuple[str, ...] = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
LANE_KEYS: tuple[str, ...] = (
    "id",
    "is_intersection",
    "lane_type",
    "left_lane_boundary",
    "right_lane_boundary",
    "successors",
    "predecessors",
)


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


class _Bad(Exception):
    def __init__(self, stage: str, error: str) -> None:
        super().__init__(error)
        self.stage = stage
        self.error = error


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _single_value(table: pa.Table, column: str) -> str:
    data = table.column(column)
    if data.num_chunks == 1 and pa.types.is_dictionary(data.type):
        chunk = data.chunk(0)
        # a column read dictionary-encoded holds one dictionary entry when the file has one value
        if len(chunk.dictionary) == 1 and not chunk.null_count:
            values = chunk.dictionary
        else:
            values = data.unique()
    else:
        values = data.unique()
    if len(values) != 1 or values[0].as_py() in (None, ""):
        raise _Bad("validate", f"column {column} must hold one value for the whole scenario, found {len(values)}")
    return str(values[0].as_py())


def _timestamp_ns(table: pa.Table, column: str) -> int | None:
    if column not in table.column_names or table.num_rows == 0:
        return None
    value = table.column(column)[0].as_py()
    if value is None or not math.isfinite(float(value)):
        return None
    return int(value)


def _dictionary(column: pa.ChunkedArray) -> pa.DictionaryArray:
    """A string column as one dictionary array with int32 indices and string values."""
    if pa.types.is_dictionary(column.type) and column.num_chunks == 1:
        array = column.chunk(0)
    else:
        array = pc.dictionary_encode(column.cast(pa.string())).combine_chunks()
    return array.cast(pa.dictionary(pa.int32(), pa.string()))


@dataclass(frozen=True)
class _Tracks:
    """One scenario's validated object rows as arrays; tables are built once per chunk."""

    track_codes: np.ndarray  # indices into track_names
    track_names: pa.Array
    type_codes: np.ndarray  # indices into type_names
    type_names: pa.Array
    timestep: np.ndarray
    observed: np.ndarray
    category: np.ndarray
    floats: tuple[np.ndarray, ...]  # FLOAT_COLUMNS, in order

    def __len__(self) -> int:
        return len(self.timestep)


@dataclass(frozen=True)
class _Map:
    """One scenario's parsed lane segments (converted to columns once per chunk)."""

    name: str
    lanes: list


@dataclass(frozen=True)
class _Part:
    source: ScenarioSource
    scenario: dict
    tracks: _Tracks
    map: _Map


def _read_tracks(source: ScenarioSource) -> tuple[_Tracks, dict]:
    try:
        # string columns come back dictionary-encoded straight from the parquet pages; one thread,
        # no pre-buffering: these files are small and each reader process has a core of its own
        parquet = pq.ParquetFile(source.parquet_path, pre_buffer=False, read_dictionary=DICTIONARY_COLUMNS)
        present = set(parquet.schema_arrow.names)
        missing = [c for c in TRACK_COLUMNS if c not in present]
        if missing:
            raise _Bad("validate", f"missing columns {', '.join(missing)}; not an AV2 scenario file")
        table = parquet.read(columns=[*TRACK_COLUMNS, *(c for c in OPTIONAL_TRACK_COLUMNS if c in present)],
                             use_threads=False)
    except _Bad:
        raise
    except Exception as exc:  # pyarrow raises several types for truncated or foreign files
        raise _Bad("read_tracks", f"unreadable parquet ({_one_line(exc)}); re-download or regenerate the file")
    if table.num_rows == 0:
        raise _Bad("validate", "no object rows")
    with_nulls = [c for c in TRACK_COLUMNS if table.column(c).null_count]
    if with_nulls:
        raise _Bad("validate", f"null values in columns {', '.join(with_nulls)}; every AV2 object row has them all")
    file_id = _single_value(table, "scenario_id")
    if file_id != source.scenario_id:
        raise _Bad("validate", f"scenario_id column says {file_id} but the file name says {source.scenario_id}")
    focal = _single_value(table, "focal_track_id")
    city = _single_value(table, "city")

    tracks = _dictionary(table.column("track_id"))
    track_code = tracks.indices.to_numpy()
    track_names = tracks.dictionary
    timestep = table.column("timestep").cast(pa.int64()).to_numpy()
    floats = tuple(table.column(name).cast(pa.float64()).to_numpy() for name in FLOAT_COLUMNS)
    for name, values in zip(FLOAT_COLUMNS, floats):
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise _Bad(
                "validate",
                f"{int(bad.sum())} non-finite {name} values "
                f"(first: track {track_names[track_code[row]]}, timestep {timestep[row]})",
            )
    category = table.column("object_category").cast(pa.int64()).to_numpy()
    if category.min() < 0 or category.max() > 127:
        raise _Bad("validate", f"object_category values run from {category.min()} to {category.max()}; expected 0..3")
    first_step = int(timestep.min())
    span = int(timestep.max()) - first_step + 1
    if first_step < 0 or span > MAX_TIMESTEP_SPAN:
        raise _Bad("validate", f"timestep values run from {first_step} to {first_step + span - 1}; expected 0..109")
    step_offset = timestep - first_step
    steps = np.flatnonzero(np.bincount(step_offset, minlength=span)) + first_step
    rows_per_key = np.bincount(track_code.astype(np.int64) * span + step_offset)
    if rows_per_key.max() > 1:
        dup = int(np.argmax(rows_per_key > 1))
        raise _Bad(
            "validate",
            f"{int((rows_per_key[rows_per_key > 1] - 1).sum())} duplicate (track, timestep) rows "
            f"(first: track {track_names[dup // span]}, timestep {dup % span + first_step})",
        )
    names = track_names.to_pylist()
    focal_code = names.index(focal) if focal in names else -1
    if focal_code < 0 or not (track_code == focal_code).any():
        raise _Bad("validate", f"no rows for focal track {focal}")
    if len(steps) <= AV2_CURRENT_TIMESTEP_INDEX:
        raise _Bad("validate", f"only {len(steps)} timesteps; need at least {AV2_CURRENT_TIMESTEP_INDEX + 1}")
    current = steps[AV2_CURRENT_TIMESTEP_INDEX]
    if not ((track_code == focal_code) & (timestep == current)).any():
        raise _Bad("validate", f"focal track {focal} has no row at the current timestep {current}")

    types = _dictionary(table.column("object_type"))
    rows = _Tracks(
        track_codes=track_code,
        track_names=track_names,
        type_codes=types.indices.to_numpy(),
        type_names=types.dictionary,
        timestep=timestep,
        observed=table.column("observed").cast(pa.bool_()).to_numpy(),
        category=category,
        floats=floats,
    )
    scenario = {
        "scenario_id": source.scenario_id,
        "split": source.split,
        "city": city,
        "focal_track_id": focal,
        "source": "av2",
        "source_uri": str(source.parquet_path),
        "map_uri": str(source.map_path),
        "num_timesteps": len(steps),
        "num_tracks": int(np.count_nonzero(np.bincount(track_code))),
        "start_timestamp_ns": _timestamp_ns(table, "start_timestamp"),
        "end_timestamp_ns": _timestamp_ns(table, "end_timestamp"),
    }
    return rows, scenario


_POINT = pa.struct([("x", pa.float64()), ("y", pa.float64()), ("z", pa.float64())])


class _LaneSegment(msgspec.Struct):
    """The parts of a map's lane segment that ingest keeps; decoding into these skips the rest of
    the file (given centerlines, drivable areas, crossings) without building objects for it."""

    id: int
    is_intersection: bool
    lane_type: str
    left_lane_boundary: list[dict[str, float]]
    right_lane_boundary: list[dict[str, float]]
    successors: list[int]
    predecessors: list[int]
    left_lane_mark_type: str | None = None
    right_lane_mark_type: str | None = None
    left_neighbor_id: int | None = None
    right_neighbor_id: int | None = None


class _MapFile(msgspec.Struct):
    lane_segments: dict[str, _LaneSegment]


_MAP_DECODER = msgspec.json.Decoder(_MapFile)


def _boundaries(boundaries: list[list[dict[str, float]]], side: str) -> tuple[np.ndarray, np.ndarray]:
    """(sum n_i, 3) waypoints of one boundary of every lane and their counts n_i."""
    array = pa.array(boundaries, type=pa.list_(_POINT))
    points = array.flatten()
    if array.null_count or any(points.field(i).null_count for i in range(3)):
        raise ValueError(f"{side} has a missing waypoint coordinate")
    xyz = np.stack([points.field(i).to_numpy() for i in range(3)], axis=1)
    lengths = np.diff(array.offsets.to_numpy()).astype(np.int64)
    return xyz, lengths


def _lane_columns(lanes: list[_LaneSegment]) -> dict[str, object]:
    """Columns of lane segments (boundaries as numpy, the rest as Arrow arrays).

    Raises ValueError/ArrowException on a waypoint without x, y and z.
    """
    left, left_len = _boundaries([lane.left_lane_boundary for lane in lanes], "left_lane_boundary")
    right, right_len = _boundaries([lane.right_lane_boundary for lane in lanes], "right_lane_boundary")
    return {
        "left": left,
        "right": right,
        "left_len": left_len,
        "right_len": right_len,
        "lane_id": pa.array([lane.id for lane in lanes], pa.int64()),
        "lane_type": pa.array([lane.lane_type for lane in lanes], pa.string()),
        "is_intersection": pa.array([lane.is_intersection for lane in lanes], pa.bool_()),
        "left_lane_mark_type": pa.array([lane.left_lane_mark_type for lane in lanes], pa.string()),
        "right_lane_mark_type": pa.array([lane.right_lane_mark_type for lane in lanes], pa.string()),
        "successors": pa.array([lane.successors for lane in lanes], pa.list_(pa.int64())),
        "predecessors": pa.array([lane.predecessors for lane in lanes], pa.list_(pa.int64())),
        "left_neighbor_id": pa.array([lane.left_neighbor_id for lane in lanes], pa.int64()),
        "right_neighbor_id": pa.array([lane.right_neighbor_id for lane in lanes], pa.int64()),
    }


_MALFORMED_LANE = (ValueError, pa.ArrowException)


def _describe_bad_lane(lanes: list, map_name: str) -> str | None:
    """What is wrong with the first bad lane segment of a generically parsed map, if anything."""
    for lane in lanes:
        if not isinstance(lane, dict):
            return f"malformed map {map_name}: a lane segment is not an object"
        missing = [k for k in LANE_KEYS if k not in lane]
        if missing:
            return f"malformed map {map_name}: lane segment {lane.get('id')} lacks {', '.join(missing)}"
        for side in ("left_lane_boundary", "right_lane_boundary"):
            points = lane[side]
            if not isinstance(points, list) or not points:
                return f"malformed map {map_name}: lane segment {lane['id']} has an empty {side}"
            if not all(isinstance(p, dict) and {"x", "y", "z"} <= p.keys() for p in points):
                return f"malformed map {map_name}: lane segment {lane['id']} {side} needs x, y, z waypoints"
    return None


def _describe_bad_waypoints(m: _Map) -> str | None:
    for lane in m.lanes:
        for side in ("left_lane_boundary", "right_lane_boundary"):
            if not all({"x", "y", "z"} <= p.keys() for p in getattr(lane, side)):
                return f"malformed map {m.name}: lane segment {lane.id} {side} needs x, y, z waypoints"
    return None


def _why_map_is_bad(data: bytes, map_name: str, typed_error: msgspec.MsgspecError) -> str:
    """A one-line reason for a map the typed decoder refused: said in AV2's terms where possible."""
    try:
        raw = msgspec.json.decode(data)
    except msgspec.DecodeError as exc:
        return f"malformed map {map_name} ({_one_line(exc)})"
    lanes = raw.get("lane_segments") if isinstance(raw, dict) else None
    if not isinstance(lanes, dict):
        return f"malformed map {map_name}: no lane_segments object"
    described = _describe_bad_lane(list(lanes.values()), map_name)
    return described or f"malformed map {map_name}: {str(typed_error).strip().splitlines()[0]}"


def _read_map(source: ScenarioSource) -> _Map:
    if source.map_path is None:
        raise _Bad(
            "read_map",
            f"no log_map_archive_{source.scenario_id}.json beside {source.parquet_path.name}; copy the scenario's map there",
        )
    map_name = source.map_path.name
    try:
        data = source.map_path.read_bytes()
    except OSError as exc:
        raise _Bad("read_map", f"unreadable map {map_name} ({_one_line(exc)})")
    try:
        decoded = _MAP_DECODER.decode(data)
    except msgspec.MsgspecError as exc:
        raise _Bad("read_map", _why_map_is_bad(data, map_name, exc))
    return _Map(map_name, list(decoded.lane_segments.values()))


def _dictionary_column(codes: Sequence[np.ndarray], names: Sequence[pa.Array]) -> pa.DictionaryArray:
    """Per-scenario dictionary codes and values as one dictionary array (values may repeat)."""
    offset = np.cumsum([0] + [len(n) for n in names[:-1]])
    indices = np.concatenate([c.astype(np.int32) + np.int32(o) for c, o in zip(codes, offset)])
    return pa.DictionaryArray.from_arrays(pa.array(indices), pa.concat_arrays(list(names)))


def _index_within(counts: np.ndarray) -> np.ndarray:
    """0..n_i-1 for each group of n_i consecutive rows."""
    starts = np.cumsum(counts) - counts
    return (np.arange(int(counts.sum())) - np.repeat(starts, counts)).astype(np.int32)


def _states_table(parts: Sequence[_Part]) -> pa.Table:
    tracks = [p.tracks for p in parts]
    counts = np.array([len(t) for t in tracks], dtype=np.int64)
    ids = pa.array([p.source.scenario_id for p in parts], pa.string())
    columns = {
        "scenario_id": pa.DictionaryArray.from_arrays(
            pa.array(np.repeat(np.arange(len(parts), dtype=np.int32), counts)), ids
        ),
        "track_id": _dictionary_column([t.track_codes for t in tracks], [t.track_names for t in tracks]),
        "timestep": pa.array(np.concatenate([t.timestep for t in tracks]).astype(np.int16)),
        "observed": pa.array(np.concatenate([t.observed for t in tracks])),
        "object_type": _dictionary_column([t.type_codes for t in tracks], [t.type_names for t in tracks]),
        "object_category": pa.array(np.concatenate([t.category for t in tracks]).astype(np.int8)),
    }
    for i, name in enumerate(FLOAT_COLUMNS):
        columns[name] = pa.array(np.concatenate([t.floats[i] for t in tracks]))
    columns["row_index"] = pa.array(_index_within(counts))
    return pa.table(columns)


def _lanes_table(parts: Sequence[_Part]) -> tuple[pa.Table | None, dict[int, str]]:
    """lane_segments rows of all the parts, or (None, reason by part index) if some maps are bad.

    The columns of all the chunk's lanes are converted in one go; only when that fails is each
    map converted alone, to find the bad ones.
    """
    maps = [p.map for p in parts]
    try:
        cols = _lane_columns([lane for m in maps for lane in m.lanes])
    except _MALFORMED_LANE:
        bad = {}
        for i, m in enumerate(maps):
            try:
                _lane_columns(m.lanes)
            except _MALFORMED_LANE as exc:
                bad[i] = _describe_bad_waypoints(m) or f"malformed map {m.name}: {_one_line(exc)}"
        if not bad:
            raise
        return None, bad
    counts = np.array([len(m.lanes) for m in maps], dtype=np.int64)
    scenario_of_lane = np.repeat(np.arange(len(maps)), counts)
    left, right, left_len, right_len = cols["left"], cols["right"], cols["left_len"], cols["right_len"]
    bad: dict[int, str] = {}
    for i in np.unique(scenario_of_lane[(left_len == 0) | (right_len == 0)]):
        lanes = maps[i].lanes
        lane = next(lane for lane in lanes if not (lane.left_lane_boundary and lane.right_lane_boundary))
        side = "right_lane_boundary" if lane.left_lane_boundary else "left_lane_boundary"
        bad.setdefault(int(i), f"malformed map {maps[i].name}: lane segment {lane.id} has an empty {side}")
    lane_ids = cols["lane_id"].to_numpy(zero_copy_only=False)
    end = np.cumsum(counts)
    for i, m in enumerate(maps):
        if len(np.unique(lane_ids[end[i] - counts[i] : end[i]])) != counts[i]:
            bad.setdefault(i, f"malformed map {m.name}: repeated lane segment ids")
    for xyz, lengths in ((left, left_len), (right, right_len)):
        bad_points = ~np.isfinite(xyz).all(axis=1)
        if bad_points.any():
            lane_of_point = np.repeat(np.arange(len(lengths)), lengths)
            for i in np.unique(scenario_of_lane[lane_of_point[bad_points]]):
                bad.setdefault(int(i), f"malformed map {maps[i].name}: non-finite boundary coordinates")
    if bad:
        return None, bad
    centerline, width = midpoint_lines(left, left_len, right, right_len)

    def ragged(values: np.ndarray, lengths: np.ndarray) -> pa.ListArray:
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
        return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values))

    def fixed(values: np.ndarray) -> pa.FixedSizeListArray:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), CENTERLINE_NUM_POINTS)

    ids = pa.array([p.source.scenario_id for p in parts], pa.string())
    table = pa.table(
        {
            "scenario_id": pa.DictionaryArray.from_arrays(pa.array(scenario_of_lane.astype(np.int32)), ids),
            "lane_id": cols["lane_id"],
            "lane_index": pa.array(_index_within(counts)),
            "lane_type": cols["lane_type"],
            "is_intersection": cols["is_intersection"],
            "left_lane_mark_type": cols["left_lane_mark_type"],
            "right_lane_mark_type": cols["right_lane_mark_type"],
            "left_boundary_x": ragged(left[:, 0], left_len),
            "left_boundary_y": ragged(left[:, 1], left_len),
            "left_boundary_z": ragged(left[:, 2], left_len),
            "right_boundary_x": ragged(right[:, 0], right_len),
            "right_boundary_y": ragged(right[:, 1], right_len),
            "right_boundary_z": ragged(right[:, 2], right_len),
            "successors": cols["successors"],
            "predecessors": cols["predecessors"],
            "left_neighbor_id": cols["left_neighbor_id"],
            "right_neighbor_id": cols["right_neighbor_id"],
            "centerline_x": fixed(centerline[:, :, 0]),
            "centerline_y": fixed(centerline[:, :, 1]),
            "centerline_z": fixed(centerline[:, :, 2]),
            "lane_width_m": pa.array(width),
        }
    )
    return table, {}


def _failure(source: ScenarioSource, stage: str, error: str) -> IngestFailure:
    uri = source.map_path if stage == "read_map" and source.map_path is not None else source.parquet_path
    return IngestFailure(str(uri), source.scenario_id, stage, error)


def _read_part(source: ScenarioSource) -> _Part | IngestFailure:
    try:
        tracks, scenario = _read_tracks(source)
        lanes = _read_map(source)
    except _Bad as bad:
        return _failure(source, bad.stage, bad.error)
    except Exception as exc:  # anything unforeseen is still one scenario's failure, not the run's
        return _failure(source, "read_tracks", _one_line(exc))
    return _Part(source, scenario, tracks, lanes)


def _assemble(parts: list[_Part], failures: list[IngestFailure]) -> TableBatch | None:
    """The parts' tables; scenarios whose maps turn out bad are moved to `failures`."""
    while parts:
        lanes, bad = _lanes_table(parts)
        if not bad:
            break
        failures.extend(_failure(parts[i].source, "read_map", reason) for i, reason in sorted(bad.items()))
        parts = [p for i, p in enumerate(parts) if i not in bad]
    if not parts:
        return None
    counts = tuple(len(p.map.lanes) for p in parts)
    scenarios = tuple(p.scenario | {"num_lane_segments": n} for p, n in zip(parts, counts))
    return TableBatch(scenarios, _states_table(parts), lanes, tuple(len(p.tracks) for p in parts), counts)


@contextlib.contextmanager
def _no_cyclic_gc() -> Iterator[None]:
    """Parsed maps are large trees of fresh dicts and lists without reference cycles: reference
    counting frees them, and the cyclic collector would only walk them over and over (measured:
    it doubles the cost of parsing a map)."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def read_av2_chunk(sources: Sequence[ScenarioSource]) -> tuple[TableBatch | None, list[IngestFailure]]:
    """Reads several scenarios (one worker task): the good ones as one TableBatch, and the failures.

    Each scenario is read and validated alone; the tables are then built once for the chunk,
    which saves the fixed cost of many small Arrow and numpy calls per scenario.
    """
    with _no_cyclic_gc():
        return _read_chunk(sources)


def _read_chunk(sources: Sequence[ScenarioSource]) -> tuple[TableBatch | None, list[IngestFailure]]:
    failures: list[IngestFailure] = []
    parts = []
    for source in sources:
        part = _read_part(source)
        (failures if isinstance(part, IngestFailure) else parts).append(part)
    try:
        return _assemble(parts, failures), failures
    except Exception as exc:  # noqa: BLE001 - something unforeseen broke the chunk
        if len(parts) == 1:
            return None, [*failures, _failure(parts[0].source, "read_map", _one_line(exc))]
    # build it scenario by scenario, so that only the culprit fails
    batches = []
    for part in parts:
        try:
            batch = _assemble([part], failures)
        except Exception as exc:  # noqa: BLE001 - one scenario's failure, not the run's
            failures.append(_failure(part.source, "read_map", _one_line(exc)))
            continue
        if batch is not None:
            batches.append(batch)
    return (TableBatch.of(batches) if batches else None), failures


def read_av2_scenario(source: ScenarioSource) -> ScenarioTables | IngestFailure:
    """Reads and validates one scenario; bad input comes back as an IngestFailure."""
    batch, failures = read_av2_chunk([source])
    return failures[0] if failures else batch.split()[0]
